"""The command-line commands: argparse, printing and exit codes, one module per command."""
