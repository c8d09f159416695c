Pendulum-v1:
  n_timesteps: 20000
  policy: MlpPolicy
  cql_alpha: 0.1
  learning_rate: 0.001
  buffer_size: 200000
  learning_starts: 200
  batch_size: 64
  gamma: 0.98
  tau: 0.01
  exploration_initial_eps: 0.2
  exploration_final_eps: 0.0
  policy_kwargs: dict(net_arch=[64, 64])
DGQL/BinGrasp-v0:
  n_timesteps: 400000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  cql_alpha: 1.0
  demo_ratio: 0.5
  learning_rate: 0.0003
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 32
  gamma: 0.97
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  policy_kwargs: dict(net_arch=[64, 64])
  env_kwargs:
    proprioception: true
DGQL/BinGraspState-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  cql_alpha: 1.0
  demo_ratio: 0.5
  learning_rate: 0.0003
  buffer_size: 200000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.97
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  policy_kwargs: dict(net_arch=[64, 64])
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  env_kwargs:
    object_centric: true
