"""One module per `hotfloc` subcommand: add_arguments(parser) and run(args) -> int."""
