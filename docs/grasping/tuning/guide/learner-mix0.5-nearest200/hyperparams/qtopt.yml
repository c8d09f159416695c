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
  policy_kwargs: dict(net_arch=[64, 64])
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
  policy_kwargs: dict(net_arch=[64, 64])
DGQL/BinGrasp-v0:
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
  policy_kwargs: dict(net_arch=[64, 64])
DGQL/BinGraspState-v0:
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
  policy_kwargs: dict(net_arch=[64, 64])
  env_kwargs:
    object_centric: true
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  demo_ratio: 0.5
DGQL/BinGraspReplay-v0:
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
  policy_kwargs: dict(net_arch=[64, 64])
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
DGQL/BinGraspStateReplay-v0:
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
  policy_kwargs: dict(net_arch=[64, 64])
  env_kwargs:
    object_centric: true
    num_stages: 25
    replay_noise: 0.05
    start_pool_size: 64
    fresh_replay_share: 0.1
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  n_envs: 1
  callback:
  - dgql_sb3.callbacks.CurriculumCallback:
      threshold: 0.8
      eval_freq: 500
      n_eval_episodes: 10
      final_stage_eval_freq: 5000
DGQL/Guided-v0:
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
  policy_kwargs: dict(net_arch=[64, 64])
  env_kwargs:
    object_centric: true
    num_stages: 25
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
  n_envs: 1
  callback:
  - dgql_sb3.callbacks.CurriculumCallback:
      gate: relative
      threshold: 0.8
      eval_freq: 500
      n_eval_episodes: 10
      final_stage_eval_freq: 5000
      store_prefix: true
