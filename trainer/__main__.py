"""``python -m trainer {train,evaluate,paper-tables}``."""

from trainer.cli import main

raise SystemExit(main())
