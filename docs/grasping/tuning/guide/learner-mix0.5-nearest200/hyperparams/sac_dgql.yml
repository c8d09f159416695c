# SAC (Stable-Baselines3) driven by the DGQL curriculum: the same noisy-replay envs and
# CurriculumCallback as DGQL with QT-Opt (hyperparams/qtopt.yml), so that the grasping comparison
# (dgql_sb3/experiments/grasping/) can ask whether DGQL needs QT-Opt. The env settings and the
# callback are those of qtopt.yml's entries of the same ids; the SAC settings are SB3's defaults
# with the network, batch, gamma, buffer and learning_starts of QT-Opt's BinGrasp entries.
# Named sac_dgql.yml, not sac.yml: the zoo entry reads hyperparams/<algo>.yml by default and a sac.yml
# here would hide rl_zoo3's own SAC settings for every other env.
# python -m dgql_sb3.zoo train --algo sac --env DGQL/BinGraspStateReplay-v0 -conf hyperparams/sac_dgql.yml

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
  policy_kwargs: "dict(net_arch=[64, 64])"
  normalize: "{'norm_obs': True, 'norm_reward': False}"  # as QT-Opt's BinGraspState entry (qtopt.yml)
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

DGQL/BinGraspReplay-v0:
  n_timesteps: 200000
  policy: CnnPolicy
  learning_rate: 0.0001
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.9
  tau: 0.005
  policy_kwargs: "dict(net_arch=[256])"
  callback:
    - dgql_sb3.callbacks.CurriculumCallback:
        threshold: 0.8
        eval_freq: 5000
        n_eval_episodes: 10
