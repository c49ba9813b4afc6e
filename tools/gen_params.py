#!/usr/bin/env python3
"""Regenerate what is derived from the parameter declarations: params/default.params,
params/sim_default.params and params/README.md.  tests/test_param_files.py fails when they are stale.

  python tools/gen_params.py           write them
  python tools/gen_params.py --check   exit 1 if any is out of date (writes nothing)
"""
from __future__ import annotations

import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

from flightctl.param_decls import default_params  # noqa: E402
from flightctl.params import markdown_table  # noqa: E402
from sim_bridge.param_decls import default_sim_params  # noqa: E402
from flightctl import cli_args  # noqa: E402

HEADER = "generated from the declared defaults by tools/gen_params.py; edit the declarations, not this file"


def render() -> dict[str, str]:
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, params, compid in (("default.params", default_params(), 1),
                                     ("sim_default.params", default_sim_params(), 200)):
            path = Path(tmp) / name
            params.save_qgc(path, sysid=1, compid=compid, header=HEADER)
            out[name] = path.read_text()
    intro = ("# Parameters\n\nGenerated from the declarations (`flightctl/param_decls.py`, "
             "`sim_bridge/param_decls.py`) by `tools/gen_params.py`; a test fails when it is stale.\n\n"
             "| file | program | what |\n|---|---|---|\n"
             "| `default.params` | flightctl | the declared defaults: our best tuning |\n"
             "| `paper.params` | flightctl | the paper's Table 1-2 values and its architecture |\n"
             "| `sim_default.params` | sim_bridge | the simulator's declared defaults |\n"
             "| `sim_paper.params` | sim_bridge | the paper's true vehicle and disturbance model |\n\n"
             "Load with `flightctl --params FILE` / `sim_bridge --params FILE`; inspect with "
             "`flightctl params list|show|check|diff|export` (and `sim_bridge params ...`).\n\n")
    out["README.md"] = (intro + markdown_table(default_params().decls, title="flightctl").replace("# flightctl", "# flightctl (component 1)", 1)
                        + "\n" + markdown_table(default_sim_params().decls, title="sim_bridge (component 200)"))
    return out


def main(argv=None) -> int:
    ap = cli_args.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="only check; exit 1 when a file is stale")
    args = ap.parse_args(argv)
    stale = []
    for name, text in render().items():
        path = ROOT / "params" / name
        if not path.exists() or path.read_text() != text:
            stale.append(name)
            if not args.check:
                path.write_text(text)
    if args.check:
        if stale:
            print(f"stale: {', '.join(stale)} (run python tools/gen_params.py)", file=sys.stderr)
        return 1 if stale else 0
    print(f"wrote {', '.join(stale) or 'nothing (all up to date)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
