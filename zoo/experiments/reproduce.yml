# Experiment recipe read by `crowdswitch reproduce` (one entry per preset).
# Numbers here are the only copy: code reads them, never repeats them.
presets:
  paper:
    n_cases: 500          # CrowdNav's test set: seeds 1000 .. 1499
    batch_size: 500       # cases simulated side by side
    scenarios: [circle_crossing, square_crossing, pillar_crossing, corridor, dense_circle_crossing]
    train_env: crowdsim/SquareCrossing-v0
    seeds: [0]            # seed s: AWAC seed s, flow seed s (`crowdswitch sweep --seeds` replaces the list)
    n_timesteps: null     # null: the AWAC recipe's n_timesteps (zoo/hyperparams/awac.yml)
    flow_overrides: {}    # on top of zoo/hyperparams/flow.yml
    orca: {}              # ORCAPolicy options of the ORCA method and the switching fallback ({}: CrowdNav's)
    random_switch_seeds: {circle_crossing: 100, default: 10}   # the paper averages 100 seeds (circle)
    random_switch_match: [paper, local_ensemble, clearance]   # random switching at each one's measured rate
    trajectory_examples: 4
    train_threads: 2      # torch threads of the AWAC and flow fits (their numbers depend on it)
    workers: auto         # local worker processes, one per core
  quick:
    n_cases: 30
    batch_size: 30
    scenarios: [circle_crossing, square_crossing, pillar_crossing]
    train_env: crowdsim/SquareCrossing-v0
    seeds: [0]
    n_timesteps: 200
    flow_overrides: {max_epochs: 3, hidden: 32}
    rule_settings: [clearance]           # null or absent: every rule of flow.yml
    random_switch_seeds: {default: 2}
    random_switch_match: [paper, local_ensemble]
    trajectory_examples: 4
    train_threads: 2
    workers: auto
  tiny:                   # the test suite's sweep: every stage, as small as it runs
    n_cases: 4
    batch_size: 4
    scenarios: [circle_crossing, square_crossing]
    train_env: crowdsim/SquareCrossing-v0
    seeds: [0, 1]
    n_timesteps: 10
    dataset_overrides: {n_episodes: 8}   # on top of the recipes' dataset blocks
    flow_overrides: {max_epochs: 1, hidden: 16, patience: 1}
    flow_settings: [paper, local]        # null or absent: every setting of flow.yml
    rule_settings: [clearance]
    random_switch_seeds: {default: 1}
    random_switch_match: [paper]
    trajectory_examples: 2
    workers: 1

# scenario name -> CrowdNavEnv options
scenarios:
  circle_crossing: {scenario: circle_crossing}
  square_crossing: {scenario: square_crossing}
  pillar_crossing: {scenario: pillar_crossing}
  corridor: {scenario: corridor}
  dense_circle_crossing: {scenario: circle_crossing, human_num: 10}

# The paper's Tables I (square crossing) and II (circle crossing): success, collision, nav time mean/std,
# and Table III (outcome changes against learning-only over the 500 circle-crossing cases).
paper_results:
  square_crossing:
    ORCA: {success: 1.000, collision: 0.000, nav_time_mean: 8.49, nav_time_std: 1.13}
    learning: {success: 0.912, collision: 0.078, nav_time_mean: 8.29, nav_time_std: 0.31}
  circle_crossing:
    ORCA: {success: 1.000, collision: 0.000, nav_time_mean: 10.02, nav_time_std: 0.96}
    learning: {success: 0.638, collision: 0.362, nav_time_mean: 8.70, nav_time_std: 0.87}
    random_switching: {success: 0.778, collision: 0.222, nav_time_mean: 8.98, nav_time_std: 0.70, switching_rate: 0.604}
    proposed: {success: 0.978, collision: 0.022, nav_time_mean: 8.84, nav_time_std: 0.84, switching_rate: 0.604}
paper_outcome_changes:
  circle_crossing:
    random_switching: {S-S: 260, S-F: 59, F-S: 129, F-F: 52}
    proposed: {S-S: 318, S-F: 1, F-S: 171, F-F: 10}
