"""One module per ``lmpcc`` command: each parses its arguments, calls the library and prints.

:mod:`lmpcc.cli` registers them (``register(subparsers)`` of each module in :data:`lmpcc.cli.COMMANDS`);
:mod:`lmpcc.commands.arguments` holds the options several commands share.
"""
