"""The command line, one module per command group, each with its ``add_parser(sub)`` and its
``main(args)`` (``ringlocd/cli.py`` only assembles them). A command parses its arguments and
calls the core, the drivers, the service or a bench; nothing else happens here."""
