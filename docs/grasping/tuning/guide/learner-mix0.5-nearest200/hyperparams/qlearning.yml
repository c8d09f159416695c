# hyperparameters of tabular Q-learning (dgql_sb3.QLearning, the paper's "standard Q-learning") on the gridworlds.
#   plain Q-learning:  python -m dgql_sb3.zoo train --algo qlearning --env DGQL/LineGrid-v0
#   DGQL+Q-learning:   python -m dgql_sb3.zoo train --algo qlearning --env DGQL/LineGridReplay-v0
# The ...Replay-v0 ids load the shipped shortest-path demo (demos/*.npz); DGQL = Q-learning + CurriculumCallback.
# dgql_sb3/experiments/value_propagation.py reads its Q-learning and curriculum settings from this file.
# Standard settings, not tuned for either method: step size 0.5, a zero-initialised table, constant epsilon 0.1
# (greedy ties are broken at random, so an untrained table explores by a random walk).

default_gridworld: &gridworld
  policy: 'TabularPolicy'
  learning_rate: 0.5
  gamma: 0.99
  initial_value: 0.0
  exploration_fraction: 0.0
  exploration_initial_eps: 0.1
  exploration_final_eps: 0.1

dgql_curriculum: &curriculum
  callback:
    - dgql_sb3.CurriculumCallback:
        threshold: 0.8
        eval_every_episodes: 1  # Algorithm 1: evaluate the stage after every training episode
        eval_freq: 100          # ... and every 100 steps once at stage 0, for the log
        n_eval_episodes: 10
        stage_check: evaluation # or `training`: decide from the last `window` training episodes, no eval steps
        window: 10

DGQL/RoomsGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 2e5

DGQL/RoomsGridReplay-v0:
  <<: [*gridworld, *curriculum]
  n_timesteps: !!float 2e4
  env_kwargs:
    replay_noise: 0.1

DGQL/LineGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 2e5

DGQL/LineGridReplay-v0:
  <<: [*gridworld, *curriculum]
  n_timesteps: !!float 2e4
  env_kwargs:
    replay_noise: 0.1

DGQL/MazeGrid-v0:
  <<: *gridworld
  n_timesteps: !!float 2e5

DGQL/MazeGridReplay-v0:
  <<: [*gridworld, *curriculum]
  n_timesteps: !!float 2e4
  env_kwargs:
    replay_noise: 0.1
