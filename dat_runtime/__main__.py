"""python -m dat_runtime: the same command line as dat-runtime."""

from dat_runtime.cli import main

main()
