"""The one command line, ``skein ...``: ``main`` and one ``cmd_*`` module per subcommand,
the local-swarm launcher and its live table and report. Only this sub-package of
``agent/`` may import plots and the simulator."""
