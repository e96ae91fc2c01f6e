"""Placeholder: this sub-command is not implemented yet."""
HELP = "(not implemented yet)"


def configure(parser):
    pass


def main(args):
    import sys
    print("rnfc-cosim: this command is not implemented yet", file=sys.stderr)
    return 2
