# CQL on QT-Opt (dgql_sb3.cql.CQLQTOpt), Box actions: demos (in a separate demo buffer, half of
# each batch, as RLPD) plus online data. python -m dgql_sb3.zoo train --algo cql_qtopt --env <id>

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
  policy_kwargs: "dict(net_arch=[64, 64])"

# From pixels: QT-Opt's image entry (qtopt.yml: CnnPolicy = QT-Opt's PixelEncoder, [64, 64] heads, batch 32,
# the settings of the state entries). The demo mix's online part is SB3's ReplayBuffer (two frames per
# transition: 50,000 transitions of 64 px frames are ~1.2 GB).
DGQL/BinGrasp-v0:
  n_timesteps: 400000
  policy: CnnPolicy
  demos: demos/bingrasp_100.npz
  cql_alpha: 1.0
  demo_ratio: 0.5  # half of each batch from the demos (a DemoMixReplayBuffer, as RLPD)
  learning_rate: 0.0003
  buffer_size: 50000
  learning_starts: 1000
  batch_size: 32
  gamma: 0.97
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"

# The network and batch of QT-Opt's (and DGQL's) BinGraspState entry, so the grasping comparison
# (dgql_sb3/experiments/grasping/) compares methods, not model sizes: [256, 256] with batch 256
# cost 25x QT-Opt's CPU time per gradient step (docs/grasping/README.md).
DGQL/BinGraspState-v0:
  n_timesteps: 400000
  policy: MlpPolicy
  demos: demos/bingrasp_100.npz
  demo_env_id: DGQL/BinGraspState-v0
  cql_alpha: 1.0
  demo_ratio: 0.5  # half of each batch from the demos (a DemoMixReplayBuffer, as RLPD)
  learning_rate: 0.0003
  buffer_size: 200000
  learning_starts: 1000
  batch_size: 64
  gamma: 0.97
  exploration_fraction: 0.1
  exploration_initial_eps: 0.5
  exploration_final_eps: 0.1
  policy_kwargs: "dict(net_arch=[64, 64])"
  normalize: "{'norm_obs': True, 'norm_reward': False}"  # as QT-Opt's BinGraspState entry (qtopt.yml)
  env_kwargs:
    object_centric: true  # the observation of every method (qtopt.yml)