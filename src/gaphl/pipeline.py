"""The cached stage runner's entry point: ``python -m gaphl.pipeline run|status|clean`` (the code:
``gaphl.runner``).

Every name of the runner's modules is re-exported here (``from gaphl import pipeline as pl;
pl.cmd_run(...)``).
"""

from __future__ import annotations

import sys

from gaphl.runner import cache, commands, config, execute, hashing, lock

for _module in (config, hashing, cache, execute, lock, commands):
    globals().update({k: v for k, v in vars(_module).items() if not k.startswith("__")})
del _module

if __name__ == "__main__":
    sys.exit(commands.main())
