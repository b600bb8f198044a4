# The switching administrator's recipe, keyed by the env id of its training data.
# `dataset` names the same Minari dataset as the AWAC recipe (the paper fits both on the same 200 episodes).
# `network` holds the options every setting shares and each entry of `settings` a named setting with options on
# top (it wins); both use the flat option names of sb3_crowdswitch.flows.config (NetworkConfig, TrainingConfig,
# DecisionConfig), which say where each value comes from. `paper` reproduces the paper's decision rule (eq. 10
# summed over pedestrians, mean training threshold, memoryless); `calibrated` is our better-posed one (full NLL
# z-statistic, 5 % false alarms, hysteresis); `local` judges the pedestrians within 4 m by the least familiar of
# them, which gives the paper's trade-off (docs/shield.md, "a sparser switch"). An entry with `members: K` is a
# FlowEnsemble of K such flows (seeds seed .. seed + K - 1). `rules` are named settings that fit nothing: triggers
# (sb3_crowdswitch.triggers) on top of `administrator: none` (the triggers alone decide) or of a fitted setting;
# sb3_crowdswitch.switch_setting(name) builds either kind for a shield (docs/shield.md, "Named settings").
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
    local: {setting: local}
    # three `local` flows (seeds 0, 1, 2) scoring together: the fit's randomness averages out; 8 % false
    # alarms, chosen on validation cases (docs/shield.md, "FlowEnsemble")
    local_ensemble: {setting: local, members: 3, false_alarm: 0.08}
  rules:
    # ORCA takes the step when the proposed action, held for 3 s against constant-velocity pedestrians, leaves
    # < 0.2 m clearance, or when a static edge is within 4 m; chosen on validation cases 5000-5499 of circle
    # crossing with dense circle crossing as a guard (docs/results.md, "Beyond Table II")
    clearance:
      administrator: none
      min_dwell: 1
      triggers: [{kind: clearance, horizon: 3.0, margin: 0.2}, {kind: obstacle, radius: 4.0}]
    # the training-free one-step action shield (SNCP-PPO's baseline, no familiarity model, no obstacle rule):
    # ORCA takes the step when the next 0.25 s of the proposed action would make contact
    one_step:
      administrator: none
      min_dwell: 1
      triggers: [{kind: clearance, horizon: 0.25, margin: 0.0}]
