# Experiment recipe read by `crowdswitch reproduce` (one entry per preset).
# Numbers here are the only copy: code reads them, never repeats them.
presets:
  paper:
    n_cases: 500          # CrowdNav's test set: seeds 1000 .. 1499
    batch_size: 500       # cases simulated side by side
    scenarios: [circle_crossing, square_crossing, pillar_crossing, corridor, dense_circle_crossing]
    trajectory_examples: 4
  quick:
    n_cases: 40
    batch_size: 40
    scenarios: [circle_crossing, square_crossing, pillar_crossing]
    trajectory_examples: 4

# scenario name -> CrowdNavEnv options
scenarios:
  circle_crossing: {scenario: circle_crossing}
  square_crossing: {scenario: square_crossing}
  pillar_crossing: {scenario: pillar_crossing}
  corridor: {scenario: corridor}
  dense_circle_crossing: {scenario: circle_crossing, human_num: 10}

# The paper's Tables I (square crossing) and II (circle crossing): success, collision, nav time mean/std.
paper_results:
  square_crossing:
    ORCA: {success: 1.000, collision: 0.000, nav_time_mean: 8.49, nav_time_std: 1.13}
    learning: {success: 0.912, collision: 0.078, nav_time_mean: 8.29, nav_time_std: 0.31}
  circle_crossing:
    ORCA: {success: 1.000, collision: 0.000, nav_time_mean: 10.02, nav_time_std: 0.96}
    learning: {success: 0.638, collision: 0.362, nav_time_mean: 8.70, nav_time_std: 0.87}
    random_switching: {success: 0.778, collision: 0.222, nav_time_mean: 8.98, nav_time_std: 0.70}
    proposed: {success: 0.978, collision: 0.022, nav_time_mean: 8.84, nav_time_std: 0.84}
