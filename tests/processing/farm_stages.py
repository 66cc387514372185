"""Stage registries for the farm workers in the tests (`--stages farm_stages:NAME`):
the real verify and contact sheet, and `hold`, a stage that says it started and then
takes FARM_HOLD_S seconds (a worker is killed inside it)."""

import os
import time

from station.stages import STAGES as REAL, Stage


def _hold(ctx):
    (ctx.out_dir / f"hold-started-{os.getpid()}").write_text(str(time.time()))
    time.sleep(float(os.environ.get("FARM_HOLD_S", "0")))
    return {"params": {"hold_s": float(os.environ.get("FARM_HOLD_S", "0"))}}


QUICK = {"verify": REAL["verify"], "contact_sheet": REAL["contact_sheet"]}
HOLD = {"verify": REAL["verify"], "hold": Stage("hold", _hold), "contact_sheet": REAL["contact_sheet"]}
