DGQL/LineGrid-v0:
  n_timesteps: 20000
  policy: MlpPolicy
  demos: demos/linegrid.npz
  offline_steps: 1000
  awac_lambda: 1.0
  learning_rate: 0.0003
  buffer_size: 50000
  batch_size: 64
  gamma: 0.99
  policy_kwargs: dict(net_arch=[64])
DGQL/RoomsGrid-v0:
  n_timesteps: 50000
  policy: MlpPolicy
  demos: demos/roomsgrid.npz
  offline_steps: 1000
  awac_lambda: 1.0
  learning_rate: 0.0003
  buffer_size: 50000
  batch_size: 64
  gamma: 0.99
  policy_kwargs: dict(net_arch=[64])
DGQL/MazeGrid-v0:
  n_timesteps: 80000
  policy: MlpPolicy
  demos: demos/mazegrid.npz
  offline_steps: 1000
  awac_lambda: 1.0
  learning_rate: 0.0003
  buffer_size: 50000
  batch_size: 64
  gamma: 0.99
  policy_kwargs: dict(net_arch=[64])
Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  learning_rate: 0.001
  buffer_size: 200000
  learning_starts: 200
  batch_size: 64
  gamma: 0.98
  tau: 0.01
  policy_kwargs: dict(net_arch=[64, 64])
DGQL/BinGrasp-v0:
  n_timesteps: 400000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  offline_steps: 5000
  awac_lambda: 0.1
  demo_ratio: 0.5
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 32
  gamma: 0.97
  augmentation_pad: 4
  policy_kwargs: dict(net_arch=[64, 64])
DGQL/BinGraspState-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  offline_steps: 5000
  awac_lambda: 0.1
  demo_ratio: 0.5
  learning_rate: 0.0003
  buffer_size: 200000
  batch_size: 64
  gamma: 0.97
  policy_kwargs: dict(net_arch=[64, 64])
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_kwargs:
    object_centric: true
