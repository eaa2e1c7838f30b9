"""`python -m collector ...` is `localcal ...` (for subprocesses that have an interpreter, not the script)."""

from collector.cli import main

main()
