"""`python -m rigctl`: the `rig` command."""

from rigctl.main import main

main()
