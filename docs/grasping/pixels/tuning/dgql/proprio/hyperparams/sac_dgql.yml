DGQL/BinGraspStateReplay-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  n_envs: 1
  learning_rate: 0.0003
  buffer_size: 200000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.97
  tau: 0.005
  policy_kwargs: dict(net_arch=[64, 64])
  normalize: '{''norm_obs'': True, ''norm_reward'': False}'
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
      final_stage_eval_freq: 5000
DGQL/BinGraspReplay-v0:
  n_timesteps: 200000
  policy: CnnPolicy
  learning_rate: 0.0001
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.9
  tau: 0.005
  policy_kwargs: dict(net_arch=[256])
  callback:
  - dgql_sb3.callbacks.CurriculumCallback:
      threshold: 0.8
      eval_freq: 5000
      n_eval_episodes: 10
  env_kwargs:
    proprioception: true
