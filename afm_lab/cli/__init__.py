"""The ``afm-lab`` command line. Each ``*_cmds`` module registers its own subcommands."""
