# AWAC (dgql_sb3.awac.AWAC): offline pre-training on the demos (offline_steps), then online
# fine-tuning on demos plus new data. python -m dgql_sb3.zoo train --algo awac --env <id>

DGQL/LineGrid-v0: &grid
  n_timesteps: 20000
  policy: MlpPolicy
  demos: demos/linegrid.npz
  offline_steps: 1000
  awac_lambda: 1.0
  learning_rate: 0.0003
  buffer_size: 50000
  batch_size: 64
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[64])"

DGQL/RoomsGrid-v0:
  <<: *grid
  n_timesteps: 50000
  demos: demos/roomsgrid.npz

DGQL/MazeGrid-v0:
  <<: *grid
  n_timesteps: 80000
  demos: demos/mazegrid.npz

Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 0.001
  buffer_size: 200000
  learning_starts: 200
  batch_size: 64
  gamma: 0.98
  tau: 0.01
  policy_kwargs: "dict(net_arch=[64, 64])"

# From the 64 px camera: the tuned state entry below (awac_lambda 0.1, gamma 0.97, [64, 64] heads, a
# 200,000 buffer) with the pixel pieces of qtopt.yml's image entry: CnnPolicy is QT-Opt's PixelEncoder
# (dgql_sb3/qtopt/encoders.py), DrQ's random shifts (pad 4) on s and s', batch 32. Not tuned on pixels
# (docs/results/pixels.md). Its buffer is a PixelDemoMixReplayBuffer (dgql_sb3/buffers.py): one uint8 frame
# a transition in both parts, ~2.5 GB at 200,000 (SB3's two-frame buffer: ~4.9 GB).
DGQL/BinGrasp-v0:
  n_timesteps: 400000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  offline_steps: 5000
  awac_lambda: 0.1
  demo_ratio: 0.5  # half of each batch from the demos (a DemoMixReplayBuffer, as RLPD)
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 32
  gamma: 0.97
  augmentation_pad: 4
  policy_kwargs: "dict(net_arch=[64, 64])"

# The network and batch of QT-Opt's (and DGQL's) BinGraspState entry, so the grasping comparison
# (dgql_sb3/experiments/grasping/) compares methods, not model sizes: [256, 256] with batch 256
# cost 4x QT-Opt's CPU time per gradient step (docs/grasping/README.md).
DGQL/BinGraspState-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  offline_steps: 5000
  # Tuned on validation scenes (python -m dgql_sb3.experiments.grasping_tuning, docs/grasping/tuning/tuning.md):
  # at the full budget, 0.1 gave 0.40 +- 0.05 at the end (2 seeds) where 1.0 (AWAC's default) gave 0.20,
  # passing a rule written down before the runs (docs/grasping/README.md, AWAC's tuning budget).
  awac_lambda: 0.1
  demo_ratio: 0.5  # half of each batch from the demos (a DemoMixReplayBuffer, as RLPD)
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 64
  gamma: 0.97
  policy_kwargs: "dict(net_arch=[64, 64])"
  normalize: "{'norm_obs': True, 'norm_reward': False}"  # as QT-Opt's BinGraspState entry (qtopt.yml)
  env_kwargs:
    object_centric: true  # the observation of every method (qtopt.yml)