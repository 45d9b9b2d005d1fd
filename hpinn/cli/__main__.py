"""``python -m hpinn.cli``: the library's commands (the console script adds the service's)."""

from hpinn.cli import main

main()
