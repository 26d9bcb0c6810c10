"""``fusepose eval --data DIR`` reads the body model from DIR and nothing from the
default data folder (a child process with an audit hook on every file it opens)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

from common import config
from common.body_mesh import SOURCES
from common.tracker.database import PoseDatabase
from stack import ROOT, synth_recording

# Records every file the child opens, then runs the CLI with the given arguments.
CHILD = """
import json, sys
opened = []
sys.addaudithook(lambda event, args: opened.append(str(args[0]))
                 if event == "open" and isinstance(args[0], str) else None)
from services import cli
code = cli.main(sys.argv[2:])
with open(sys.argv[1], "w") as f:
    json.dump({"code": code, "opened": opened}, f)
"""


def test_eval_reads_the_body_model_from_its_data_folder(tmp_path):
    default = config.data_dir()
    data = tmp_path / "data"
    (data / "mocap").mkdir(parents=True)
    (data / "body").mkdir()
    for name in SOURCES:   # new mtimes: the body cache of this folder is its own
        shutil.copy(default / "body" / name, data / "body" / name)
    rec = synth_recording(tmp_path / "short.rec", seconds=1.0)
    db = tmp_path / "db.npz"
    PoseDatabase.build(default, clips=["05_01"], progress=False).save(db)
    report = tmp_path / "opened.json"
    env = {**os.environ, "FUSEPOSE_CACHE": str(tmp_path / "cache")}
    env.pop("FUSEPOSE_DATA", None)
    subprocess.run([sys.executable, "-c", CHILD, str(report), "eval", str(rec), "--db", str(db),
                    "--data", str(data)], cwd=ROOT, env=env, check=True, timeout=600,
                   capture_output=True)
    got = json.loads(report.read_text())
    assert got["code"] == 0
    opened = [os.path.realpath(p) for p in got["opened"]]
    inside = lambda folder: [p for p in opened
                             if p.startswith(os.path.realpath(folder) + os.sep)]
    assert inside(default) == []
    assert {os.path.basename(p) for p in inside(data / "body")} >= set(SOURCES)
