# Behaviour cloning (dgql_sb3.bc.BC): python -m dgql_sb3.zoo train --algo bc --env <id>
# Demo paths are relative to the repository root (run the zoo from there).
# Each env step (a rollout of the clone, for the logs and EvalCallback) is followed by
# gradient_steps supervised updates on the demos; the env's own data is not learned from.

DGQL/LineGrid-v0: &grid
  n_timesteps: 500
  policy: MlpPolicy
  demos: demos/linegrid.npz
  learning_rate: 0.001
  batch_size: 32
  gradient_steps: 2
  policy_kwargs: "dict(net_arch=[64])"

DGQL/RoomsGrid-v0:
  <<: *grid
  demos: demos/roomsgrid.npz

DGQL/MazeGrid-v0:
  <<: *grid
  demos: demos/mazegrid.npz

# From the 64 px camera: CnnPolicy is QT-Opt's PixelEncoder (dgql_sb3/qtopt/encoders.py) with DrQ's random
# shifts (pad 4), as for every method of the pixel comparison. Not tuned (docs/results/pixels.md).
DGQL/BinGrasp-v0:
  n_timesteps: 5000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  learning_rate: 0.0003
  batch_size: 64
  gradient_steps: 4
  augmentation_pad: 4
  policy_kwargs: "dict(net_arch=[256])"

# Tuned on validation scenes (python -m dgql_sb3.experiments.grasping_tuning, 10 variants x 3 seeds,
# docs/grasping/tuning/tuning.md): normalized inputs (statistics of the demos' observations, as the
# RL entries normalize) and learning rate 0.003 gave 0.15 on 50 new scenes; raw inputs at 0.0003: 0.01.
DGQL/BinGraspState-v0:
  n_timesteps: 5000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  learning_rate: 0.003
  batch_size: 256
  gradient_steps: 4
  policy_kwargs: "dict(net_arch=[256, 256])"
  normalize: "{'norm_obs': True, 'norm_reward': False}"
  env_kwargs:
    object_centric: true  # the observation of every method (qtopt.yml)