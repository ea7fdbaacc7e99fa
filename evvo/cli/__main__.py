"""``python -m evvo.cli``."""

from evvo.cli import main

main()
