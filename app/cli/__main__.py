"""``python -m app.cli``: the ``hpinn`` console script."""

from app.cli import main

main()
