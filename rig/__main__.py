"""`python -m rig` = the `rig` command."""

from rig.cli import main

main()
