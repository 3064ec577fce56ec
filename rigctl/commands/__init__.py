"""One module per command group; each has `register(app)`, which adds its commands to the root `rig` app. A module
imports only typer and `rigctl.options` at load time, so `rig --help` stays fast; the layers load inside the
commands."""
