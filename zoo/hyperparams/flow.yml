# The switching administrator's recipe, keyed by the env id of its training data.
# `dataset` names the same Minari dataset as the AWAC recipe (the paper fits both on the same 200 episodes).
# Each entry under `settings` is a FlowAdministrator setting: `paper` reproduces the paper's decision rule
# (eq. 10 summed over pedestrians, mean training threshold, memoryless); `calibrated` is our better-posed one.
crowdsim/SquareCrossing-v0:
  dataset:
    n_episodes: 200
    behavior: default
    seed: 2000
  network:
    depth: 3              # 3 blocks helped the paper's eq. 10 score (AUROC 0.90-0.92 vs 0.79 with 2)
    hidden: 64
    heads: 4
    max_epochs: 100
    patience: 12
    seed: 0
  settings:
    paper: {setting: paper}
    calibrated: {setting: calibrated}
    # a sparser switch: 1 % false alarms on familiar states, memoryless (trades safety for speed)
    calibrated_fa1: {setting: calibrated, false_alarm: 0.01, exit_false_alarm: null, min_dwell: 1}
