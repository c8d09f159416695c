# QT-Opt (dgql_sb3.qtopt.QTOpt): python -m dgql_sb3.zoo train --algo qtopt --env <id>
# CEM settings are the paper's (64 samples, 6 elites, 2 iterations) unless noted.
# DGQL = QT-Opt on a ...Replay-v0 id (noisy partial demo replay) driven by CurriculumCallback.

Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 0.001
  buffer_size: 200000
  learning_starts: 200
  batch_size: 64
  gamma: 0.98
  tau: 0.01
  exploration_fraction: 0.1
  exploration_initial_eps: 0.2
  exploration_final_eps: 0.0
  policy_kwargs: "dict(net_arch=[64, 64])"

MountainCarContinuous-v0:
  n_timesteps: 50000
  policy: MlpPolicy
  learning_rate: 0.001
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.99
  exploration_fraction: 0.5
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"

# Plain QT-Opt on the grasping task from the 64 px camera (paper Figure 2a, "Qt-Opt"). The settings of
# the state entry below (gamma, exploration, [64, 64] heads) on pixels: CnnPolicy is QT-Opt's PixelEncoder
# (patch conv 16 -> conv 32 s2 -> conv 32, a 64-d LayerNorm/tanh trunk: 84k parameters with the heads),
# DrQ's random shifts (pad 4) on s and s', and the PixelReplayBuffer QT-Opt picks for images (uint8, one
# frame per transition: 200,000 transitions in ~2.5 GB). Batch 32 (Nature DQN's on Atari pixels): a
# gradient step costs ~0.65x of batch 64's here, and NatureCNN's [256] ~3x (benchmarks/results/pixels.txt).
# The frame does not show the gripper's fingers or command (docs/results/pixels.md, findings 5-7): with
# env_kwargs proprioception: true and policy: MultiInputPolicy the critic also gets the gripper's state; its gain
# is not measured cleanly yet (finding 7), and it is not the default (every method of the suite must read it).
DGQL/BinGrasp-v0: &bingrasp-image
  n_timesteps: 400000
  policy: CnnPolicy
  learning_rate: 0.0003
  buffer_size: 200000
  learning_starts: 1000
  batch_size: 32
  gamma: 0.97
  tau: 0.005
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  augmentation_pad: 4
  policy_kwargs: "dict(net_arch=[64, 64])"

# Gamma 0.97 and epsilon 0.5 -> 0.1 over the first 40,000 steps: the settings of the only DGQL runs
# that reached stage 0 (docs/results.md 2.2, items 5-7; gamma 0.9 and 0.99 were slower). object_centric adds
# the nearest object's pose, shape and size to the state: with per-object slots only, a grasp learnt
# on one object did not carry over to the others and DGQL plateaued at 0.25-0.55 per stage (2.2, item 6).
# Every method of the grasping comparison gets the same observation (dgql_sb3/experiments/grasping/).
DGQL/BinGraspState-v0: &bingrasp-state
  n_timesteps: 400000
  policy: MlpPolicy
  learning_rate: 0.0003
  buffer_size: 200000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.97
  tau: 0.005
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"
  env_kwargs:
    object_centric: true
  # Observations normalized by running statistics (VecNormalize; rewards left alone): with raw
  # state features a 1 cm object height is 0.01 of input, and QT-Opt took 12k policy steps to learn
  # "lift once, then terminate" at stage 13 (0.3-0.6 greedy success); normalized, 2k steps, 0.85-0.95
  # (docs/results.md, "DGQL on BinGrasp: what the stall was").
  normalize: "{'norm_obs': True, 'norm_reward': False}"

# DGQL from pixels: the image entry above on the curriculum of the state Replay entry below (K = 25,
# start reuse, evaluations every 500 policy steps, 5000 at the true start).
DGQL/BinGraspReplay-v0:
  <<: *bingrasp-image
  n_envs: 1
  env_kwargs:
    num_stages: 25
    replay_noise: 0.05
    start_pool_size: 64
    fresh_replay_share: 0.1
  callback:
    - dgql_sb3.callbacks.CurriculumCallback:
        threshold: 0.8
        eval_freq: 500
        n_eval_episodes: 10
        final_stage_eval_freq: 5000

# The recommended DGQL loop on state observations (benchmarks/bench_dgql_loop.py, docs/bingrasp.md):
# K = 25 stages (the shipped demos have 20-28 steps: about one demo step per stage), start reuse
# (64 pooled replay end states per stage, one reset in ten replays afresh), evaluations every
# 500 policy steps. CurriculumCallback's eval env is rebuilt from this id and kwargs (same reuse).
# Issue 43's three levers (2026-12-25; docs/results/curriculum_levers.md, "The three at the full budget"):
# half of each batch from the demos' transitions (demo_ratio, RLPD's mix; the paper's DGQL only replays
# them), stage checks from training episodes (no evaluation episodes until the true start) and a thorough
# greedy CEM (256 samples, 16 elites, 3 iterations; training's exploration keeps 64 / 6 / 2). On 200
# validation scenes, seeds 0-2: 0.87 / 0.85 / 0.80 against the entry before's 0.83 / 0.755 / 0.73
# (rule: above 0.818), the first 20-scene check at 0.8 at 140k / 135k / 255k env steps (before: 290k-310k).
DGQL/BinGraspStateReplay-v0:
  <<: *bingrasp-state
  n_envs: 1
  policy_kwargs: "dict(net_arch=[64, 64], greedy_cem=(256, 16, 3))"
  demo_ratio: 0.5
  env_kwargs:
    object_centric: true
    num_stages: 25
    replay_noise: 0.05
    start_pool_size: 64
    fresh_replay_share: 0.1
  callback:
    - dgql_sb3.callbacks.CurriculumCallback:
        threshold: 0.8
        eval_freq: 500
        n_eval_episodes: 10
        # At stage 0 (the true start) the evaluations only log: every 5000 policy steps, not 500.
        # At 500, ~37% of a 400k-env-step budget after the curriculum went to them (docs/grasping/README.md).
        final_stage_eval_freq: 5000
        stage_check: training

# The BC guide's curriculum (JSRL, paper A.2; the grasping suite's "guide", on the state and the image
# task alike): QT-Opt on DGQL/Guided-v0, whose inner env, guide and observation the suite passes, with
# DGQL's curriculum (K = 25, checks every 500 policy steps, 5000 at the true start) under JSRL's
# *relative* gate: a stage passes once its success reaches 0.8 x the best check so far. With the
# absolute gate (0.8, DGQL's) the guide stalled at 200 nearest-object demos (stage 22, 0.00) where
# the relative gate reached stage 0 (docs/results/figure5_guide.md). store_prefix: the guide's own
# steps go into the learner's buffer too, as JSRL stores the combined policy's episodes (nearest200,
# 200 validation scenes, seeds 0-2: 0.78 +- 0.08 with it, 0.73 +- 0.08 without). The learner is
# qtopt.yml's plain entry of the task (this entry's own learner keys are the state task's, for the zoo).
DGQL/Guided-v0:
  <<: *bingrasp-state
  n_envs: 1
  env_kwargs:
    object_centric: true
    num_stages: 25
  callback:
    - dgql_sb3.callbacks.CurriculumCallback:
        gate: relative
        threshold: 0.8
        eval_freq: 500
        n_eval_episodes: 10
        final_stage_eval_freq: 5000
        store_prefix: true
