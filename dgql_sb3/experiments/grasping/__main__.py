"""``python -m dgql_sb3.experiments.grasping``: the suite (:func:`dgql_sb3.experiments.grasping.cli.main`)."""

from dgql_sb3.experiments.grasping.cli import main

if __name__ == "__main__":  # not in the spawned workers, which import this module as __mp_main__
    main()
