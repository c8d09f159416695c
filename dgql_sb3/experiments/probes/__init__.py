"""Diagnostic probes of BinGrasp models and learners: questions asked of a run, not figures of the paper.

Each is a command, ``python -m dgql_sb3.experiments.probes.<name> --help``:

* :mod:`.stage_probe`: what a trained model believes at a curriculum stage (Q of a few fixed
  actions, the greedy action, greedy success; ``--held-out``: from the true start).
* :mod:`.imitation_probe`: how closely a policy imitates the scripted expert, on the demos' states
  (open loop) and from the true start (closed loop: grasp pose reached, closed there).
* :mod:`.bc_copycat`: BC with the observation's gripper command kept and hidden: does the clone
  only copy the command in force?
* :mod:`.fixed_stage`: QT-Opt at one fixed curriculum stage, with raw and with normalized
  observations: can the learner do what one stage asks, apart from the curriculum?
* :mod:`.dart_noise`: BinGrasp demo sets recorded with execution noise (DART), BC on each: does
  recovery in the demos make a clone worth following?
"""
