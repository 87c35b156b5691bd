"""`python -m animaface.controller` runs the CLI (same as the `animaface` script)."""

from animaface.controller.cli import main

main()
