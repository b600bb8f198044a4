# The shielded-agents study (`python -m sb3_crowdswitch.online_agents`, the reproduction's optional
# --with-online-agents stage): agents trained online from zoo/hyperparams/{ppo,sac,tqc}.yml plus the
# reproduction's AWAC, each evaluated raw and behind the shield. Scenarios, test cases and the flows'
# overrides come from the same-named preset of zoo/experiments/reproduce.yml.
presets:
  paper:
    algos: [ppo, sac, tqc]
    seed: 0
    n_timesteps: {}            # algo -> steps; absent: the recipe's n_timesteps
    # entries of zoo/hyperparams/flow.yml; only the paper's rule: on the shared 2-core machine the study's
    # evaluation had to stay short (add calibrated, local, local_ensemble to measure them too)
    shield_settings: [paper]
  quick:
    algos: [ppo, sac, tqc]
    seed: 0
    n_timesteps: {ppo: 2048, sac: 300, tqc: 300}
    shield_settings: [paper, local]
