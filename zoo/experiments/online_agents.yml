# The shielded-agents study (`python -m sb3_crowdswitch.online_agents`, the reproduction's optional
# --with-online-agents stage): agents trained online from zoo/hyperparams/{ppo,sac,tqc}.yml plus the
# reproduction's AWAC, each evaluated raw and behind the shield. Scenarios, test cases and the flows'
# overrides come from the same-named preset of zoo/experiments/reproduce.yml.
presets:
  paper:
    algos: [ppo, sac, tqc]
    seed: 0
    n_timesteps: {}            # algo -> steps; absent: the recipe's n_timesteps
    # entries of zoo/hyperparams/flow.yml, fitted by the reproduction's own flow tasks (same keys, same
    # cache): the paper's rule and our best (docs/shield.md); add calibrated and local to measure them too
    # (each setting adds 20 evaluations of 500 cases to the study)
    shield_settings: [paper, local_ensemble]
  quick:
    algos: [ppo, sac, tqc]
    seed: 0
    n_timesteps: {ppo: 2048, sac: 300, tqc: 300}
    shield_settings: [paper, local]
