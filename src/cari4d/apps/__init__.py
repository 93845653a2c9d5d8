"""Applications: what the `cari4d` subcommands run (demo, benchmark, batch, train, export, ...).

The top layer: an application may import anything below it; nothing imports an application.
"""
