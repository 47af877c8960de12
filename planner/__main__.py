"""`planner` and `python -m planner`: the CLI, with Ctrl-C during start-up (imports) handled too."""

import sys


def main() -> int:
    try:
        from planner.cli import main as cli_main

        return cli_main()
    except KeyboardInterrupt:
        print("planner: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
