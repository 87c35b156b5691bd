"""`python -m animaface.sim` runs the `animaface` command (the same as the console script)."""

from animaface.sim.cli import main

main()
