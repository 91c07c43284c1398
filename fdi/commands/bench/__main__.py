"""`python -m fdi.commands.bench [--quick] --out FILE.json` (the same as `mvem-fdi bench`)."""

import argparse
import sys

from . import add_parser

ap = argparse.ArgumentParser(prog="python -m fdi.commands.bench")
sub = ap.add_subparsers(dest="command", required=True)
add_parser(sub)
a = ap.parse_args(["bench", *sys.argv[1:]])
sys.exit(a.func(a))
