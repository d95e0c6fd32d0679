"""One module per `bikectl` subcommand; each defines `register(subparsers)`."""
