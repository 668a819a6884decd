"""`python -m services.coordinator ...` is the same as `flextrack ...`."""

from services.coordinator.cli import main

main()
