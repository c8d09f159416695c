DGQL/LineGrid-v0:
  n_timesteps: 500
  policy: MlpPolicy
  demos: demos/linegrid.npz
  learning_rate: 0.001
  batch_size: 32
  gradient_steps: 2
  policy_kwargs: dict(net_arch=[64])
DGQL/RoomsGrid-v0:
  n_timesteps: 500
  policy: MlpPolicy
  demos: demos/roomsgrid.npz
  learning_rate: 0.001
  batch_size: 32
  gradient_steps: 2
  policy_kwargs: dict(net_arch=[64])
DGQL/MazeGrid-v0:
  n_timesteps: 500
  policy: MlpPolicy
  demos: demos/mazegrid.npz
  learning_rate: 0.001
  batch_size: 32
  gradient_steps: 2
  policy_kwargs: dict(net_arch=[64])
DGQL/BinGrasp-v0:
  n_timesteps: 5000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  learning_rate: 0.0003
  batch_size: 64
  gradient_steps: 4
  augmentation_pad: 4
  policy_kwargs: dict(net_arch=[256])
DGQL/BinGraspState-v0:
  n_timesteps: 5000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  learning_rate: 0.003
  batch_size: 256
  gradient_steps: 4
  policy_kwargs: dict(net_arch=[256, 256])
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_kwargs:
    object_centric: true
