"""The ``pbhw`` command line: one module per command; the only place argparse appears. Heavy
imports (torch, MuJoCo, Pinocchio) are deferred to the command that runs."""
