"""The faces of the ``parallelnet`` subcommands, one module each: ``add_arguments(parser)`` and
``run(args) -> int`` (the exit code), nothing else; the work is done in the floors below."""
