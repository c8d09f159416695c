# CQL on DQN (dgql_sb3.cql.CQLDQN), Discrete actions: demos in the replay buffer plus online data.
# python -m dgql_sb3.zoo train --algo cql_dqn --env <id>

DGQL/LineGrid-v0: &grid
  n_timesteps: 20000
  policy: MlpPolicy
  demos: demos/linegrid.npz
  cql_alpha: 1.0
  learning_rate: 0.001
  buffer_size: 50000
  learning_starts: 100
  batch_size: 64
  gamma: 0.99
  train_freq: 1
  target_update_interval: 100
  exploration_fraction: 0.3
  exploration_final_eps: 0.05
  policy_kwargs: "dict(net_arch=[64])"

DGQL/RoomsGrid-v0:
  <<: *grid
  n_timesteps: 50000
  demos: demos/roomsgrid.npz

DGQL/MazeGrid-v0:
  <<: *grid
  n_timesteps: 80000
  demos: demos/mazegrid.npz
