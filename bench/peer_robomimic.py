"""Peer check (not part of `make test`): robomimic itself trains from a `zsbr export` filter key.

zsbr builds a small real pipeline in a temporary directory (a robomimic fixture file -> ingest ->
embed with the tiny random models -> retrieve nut_assembly -> `zsbr export --to robomimic`); then
robomimic 0.3.0, in a venv of its own, opens the exported file with
`SequenceDataset(..., filter_by_attribute="zsbr_nut_assembly")` (and `_failure`, and no filter)
and reports the demos and sequences it reads. They must be exactly the retrieved demos of the
`retrievals` table (sequences: the sum of their lengths, as robomimic pads every start).

robomimic needs its own environment: it pulls torch 2.14.1 and torchvision, and torchvision does
not import beside the main venv's torch 2.13.0 CPU wheel:

    python3 -m venv /tmp/robomimic-venv && /tmp/robomimic-venv/bin/pip install robomimic==0.3.0
    .venv/bin/python bench/peer_robomimic.py --robomimic-python /tmp/robomimic-venv/bin/python

Prints one line per filter key and writes bench/out/peer_robomimic.json; exit 1 on a mismatch,
2 when robomimic cannot be run (the reason is printed). The tiny models' decisions mean nothing:
what is checked is that robomimic reads exactly what zsbr decided.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from zsbr.entry import entry_point
from zsbr.errors import ZsbrError

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "bench" / "out" / "peer_robomimic.json"
TASK = "nut_assembly"
OBS_KEYS = ["robot0_eef_pos", "robot0_gripper_qpos", "object"]

# Runs in the robomimic venv: imports robomimic (and its torch) only, never zsbr.
PEER = """
import inspect, json, sys
import robomimic
import robomimic.utils.obs_utils as ObsUtils
from robomimic.utils.dataset import SequenceDataset

path, keys, obs_keys = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3])
ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": obs_keys, "rgb": []}})
wanted = dict(hdf5_path=path, obs_keys=obs_keys, dataset_keys=["actions", "rewards", "dones"], load_next_obs=False,
              frame_stack=1, seq_length=10, pad_frame_stack=True, pad_seq_length=True, get_pad_mask=False,
              goal_mode=None, hdf5_cache_mode=None, hdf5_use_swmr=True, hdf5_normalize_obs=False)
accepted = inspect.signature(SequenceDataset.__init__).parameters
report = {"robomimic_version": robomimic.__version__, "keys": {}}
for key in keys:
    dataset = SequenceDataset(**{k: v for k, v in wanted.items() if k in accepted}, filter_by_attribute=key)
    item = dataset[0] if len(dataset) else None
    report["keys"][str(key)] = {
        "demos": list(dataset.demos),
        "count_sequences": len(dataset),
        "item_actions_shape": list(item["actions"].shape) if item is not None else None,
    }
print(json.dumps(report))
"""


def build_and_export(work: Path) -> dict:
    """The zsbr side: a real pipeline and its export; returns what robomimic should read."""
    sys.path.insert(0, str(ROOT))  # tests.fixtures: the robomimic fixture factory
    from tests.fixtures.robomimic import write_robomimic_hdf5
    from zsbr.cli import main
    from zsbr.embed.config import EmbedConfig
    from zsbr.embed.job import run_embed
    from zsbr.ingest import IngestConfig, ingest_source
    from zsbr.models.tiny import write_tiny_models
    from zsbr.storage import db
    from zsbr.storage.warehouse import Warehouse

    source = write_robomimic_hdf5(work / "source.hdf5", lengths=[9, 12, 8, 15, 10, 11, 13, 7], image_size=32, seed=1)
    warehouse = Warehouse(work / "warehouse")
    ingest_source(warehouse, IngestConfig("robomimic", str(source), "peer"), progress=False)
    models = {k: str(v) for k, v in write_tiny_models(work / "tiny").items()}
    run_embed(
        warehouse,
        EmbedConfig("peer", detector=models["owlvit"], clip=models["clip"], dtype="fp32", top_k=16, k_crop=16),
        progress=False,
    )
    flags = ["--detector", models["owlvit"], "--clip", models["clip"], "--warehouse", str(warehouse.root)]
    if main(["retrieve", TASK, "--dataset", "peer", *flags]) != 0:
        raise SystemExit("zsbr retrieve failed")
    exported = work / "peer_zsbr.hdf5"
    if (
        main(
            [
                "export",
                TASK,
                "--dataset",
                "peer",
                "--to",
                "robomimic",
                str(exported),
                "--warehouse",
                str(warehouse.root),
            ]
        )
        != 0
    ):
        raise SystemExit("zsbr export failed")
    with db.read(warehouse) as con:
        rows = con.execute(
            "SELECT e.episode_id, r.retrieved, e.num_steps FROM episodes AS e LEFT JOIN retrievals AS r "
            "ON r.dataset = e.dataset AND r.episode_id = e.episode_id AND r.task = ? "
            "WHERE e.dataset = 'peer'",
            [TASK],
        ).fetchall()
    order = sorted(rows, key=lambda r: int(r[0].rsplit("_", 1)[1]))
    expected = {
        f"zsbr_{TASK}": [r for r in order if r[1]],
        f"zsbr_{TASK}_failure": [r for r in order if r[1] is False],
        "None": order,  # no filter: every demo
    }
    return {
        "exported": str(exported),
        "expected": {
            key: {"demos": [r[0] for r in rs], "count_sequences": sum(r[2] for r in rs)} for key, rs in expected.items()
        },
    }


def run_peer(python: str, exported: str, keys: list) -> dict:
    result = subprocess.run(
        [python, "-c", PEER, exported, json.dumps(keys), json.dumps(OBS_KEYS)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    if result.returncode != 0:
        print(result.stderr[-3000:], file=sys.stderr)
        raise ZsbrError(f"robomimic could not read the export ({python}): its error is above")
    return json.loads(result.stdout.strip().splitlines()[-1])


@entry_point("bench/peer_robomimic")
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--robomimic-python",
        default="/tmp/robomimic-venv/bin/python",
        help="python of a venv with robomimic 0.3.0 installed",
    )
    args = parser.parse_args()
    if not Path(args.robomimic_python).exists():
        raise ZsbrError(
            f"no {args.robomimic_python}: install robomimic 0.3.0 into a venv of its own (see the docstring)"
        )
    with tempfile.TemporaryDirectory(prefix="zsbr-peer-") as work:
        zsbr_side = build_and_export(Path(work))
        keys = [f"zsbr_{TASK}", f"zsbr_{TASK}_failure", None]
        peer = run_peer(args.robomimic_python, zsbr_side["exported"], keys)
    ok = True
    for key, expected in zsbr_side["expected"].items():
        read = peer["keys"][key]
        same = read["demos"] == expected["demos"] and read["count_sequences"] == expected["count_sequences"]
        ok &= same
        print(
            f"{'OK  ' if same else 'DIFF'} filter_by_attribute={key}: robomimic read {len(read['demos'])} demos "
            f"{read['demos']} ({read['count_sequences']} sequences); zsbr decided {expected['demos']} "
            f"({expected['count_sequences']})"
        )
    report = {
        "robomimic_version": peer["robomimic_version"],
        "ok": ok,
        "expected": zsbr_side["expected"],
        "robomimic": peer["keys"],
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(report, indent=1) + "\n")
    print(
        f"robomimic {peer['robomimic_version']}: {'reads exactly the exported demos' if ok else 'MISMATCH'}; "
        f"wrote {OUT.relative_to(ROOT)}"
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
