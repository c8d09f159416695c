# rl_zoo3 hyperparameters for DQN on the DGQL gridworlds.
#   plain DQN:  rl_zoo3 train --algo dqn --env DGQL/LineGrid-v0 --gym-packages dgql_envs -conf hyperparams/dqn.yml
#   DGQL+DQN:   rl_zoo3 train --algo dqn --env DGQL/LineGridReplay-v0 --gym-packages dgql_envs -conf hyperparams/dqn.yml
# The ...Replay-v0 ids load the shipped shortest-path demo (demos/*.npz); DGQL = DQN + CurriculumCallback.
# dgql_sb3/experiments/value_propagation.py reads its DQN and curriculum settings from this file
# (exploration_fraction * n_timesteps = the steps over which epsilon decays, whatever the study's budget).

default_gridworld: &gridworld
  policy: 'MlpPolicy'
  learning_rate: !!float 1e-3
  buffer_size: 50000
  learning_starts: 200
  batch_size: 64
  gamma: 0.99
  train_freq: 1
  gradient_steps: 1
  target_update_interval: 1
  tau: 0.02
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.1
  policy_kwargs: {net_arch: [64, 64]}

DGQL/RoomsGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 2e4
  exploration_fraction: 0.5

DGQL/RoomsGridReplay-v0:
  <<: *gridworld
  n_timesteps: !!float 2e4
  exploration_fraction: 0.5
  env_kwargs:
    replay_noise: 0.1
  callback:
    - dgql_sb3.CurriculumCallback:
        threshold: 0.8
        eval_every_episodes: 1  # Algorithm 1: evaluate the stage after every training episode
        eval_freq: 100          # ... and every 100 steps once at stage 0, for the log
        n_eval_episodes: 10
        stage_check: evaluation # or `training`: decide from the last `window` training episodes, no eval steps
        window: 10

DGQL/LineGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 2e4
  exploration_fraction: 0.5

DGQL/LineGridReplay-v0:
  <<: *gridworld
  n_timesteps: !!float 2e4
  exploration_fraction: 0.5
  env_kwargs:
    replay_noise: 0.1
  callback:
    - dgql_sb3.CurriculumCallback:
        threshold: 0.8
        eval_every_episodes: 1  # Algorithm 1: evaluate the stage after every training episode
        eval_freq: 100          # ... and every 100 steps once at stage 0, for the log
        n_eval_episodes: 10
        stage_check: evaluation # or `training`: decide from the last `window` training episodes, no eval steps
        window: 10

DGQL/MazeGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 3e4
  exploration_fraction: 0.333

DGQL/MazeGridReplay-v0:
  <<: *gridworld
  n_timesteps: !!float 3e4
  exploration_fraction: 0.333
  env_kwargs:
    replay_noise: 0.1
  callback:
    - dgql_sb3.CurriculumCallback:
        threshold: 0.8
        eval_every_episodes: 1  # Algorithm 1: evaluate the stage after every training episode
        eval_freq: 100          # ... and every 100 steps once at stage 0, for the log
        n_eval_episodes: 10
        stage_check: evaluation # or `training`: decide from the last `window` training episodes, no eval steps
        window: 10
