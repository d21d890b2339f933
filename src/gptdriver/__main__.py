"""``python -m gptdriver`` runs the command line."""

from gptdriver.cli import entry_point

entry_point()
