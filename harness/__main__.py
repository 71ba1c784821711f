"""``python -m harness`` is the ``bellwether`` command."""

from harness.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
