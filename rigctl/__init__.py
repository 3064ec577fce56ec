"""The composition root: the `rig` command and the wiring of the layers beneath it.

It only assembles parts: it parses the command line (`rigctl.main`, one module per command group under
`rigctl.commands`), picks the device backend by name (`rigctl.backends`, the one runtime importer of `sim`), opens
the store and the devices, calls one library function per command and prints what it returns. Nothing imports this
package except its entry points (the `rig` console script and `python -m rigctl`).
"""
