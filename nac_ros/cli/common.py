"""What the nac-* commands share: one way to say that something is wrong.

The rule every command follows (exit codes as argparse and shells expect):

- a problem with the arguments themselves (an unknown flag, a bad type or choice, a value out of range
  checked right after parsing) → ``parser.error(msg)``: argparse prints the usage, then
  ``prog: error: msg``, and exits 2;
- a problem found with what the arguments point to (input files, bags, run folders, a folder that holds
  another run) → ``return fail(prog, msg)``: ``prog: error: msg`` on stderr, one line, no usage, exit 2;
- Ctrl-C → one line on stderr saying what was kept and which command resumes, exit 130 (128 + SIGINT).

nac-train, nac-repro and nac-demos also report their value checks through ``fail()`` (no usage line):
that is what they printed before this rule, and their tests and users match that text.
"""
from __future__ import annotations

import sys


def fail(prog: str, msg: str) -> int:
    """Print ``prog: error: msg`` to stderr (argparse's format, without the usage); the exit code 2."""
    print(f"{prog}: error: {msg}", file=sys.stderr)
    return 2
