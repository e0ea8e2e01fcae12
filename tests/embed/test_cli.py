"""`zsbr models tiny`, `zsbr embed`, `zsbr models list` and the batch job jobs/embed.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

from tests.embed.helpers import rows
from tests.fixtures.ingested import LENGTHS
from zsbr.cli import main

JOB_PATH = Path(__file__).resolve().parents[2] / "jobs" / "embed.py"


def load_job():
    spec = importlib.util.spec_from_file_location("embed_job", JOB_PATH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_models_tiny_then_embed_then_list(ingested, tmp_path, capsys):
    out = tmp_path / "tiny"
    assert main(["models", "tiny", "--out", str(out)]) == 0
    assert "mean nothing" in capsys.readouterr().out
    base = ["--warehouse", str(ingested.root), "--dataset", "demo"]
    models = ["--detector", str(out / "owlv2"), "--clip", str(out / "clip")]
    assert main(["embed", *base, *models, "--frames", "steps:-1", "--top-k", "4", "--k-crop", "2"]) == 0
    printed = capsys.readouterr().out
    assert f"{len(LENGTHS)} computed" in printed and "meaningless" in printed
    assert rows(ingested, "SELECT count(*) FROM boxes")[0][0] == len(LENGTHS) * 4
    assert main(["models", "list", "--warehouse", str(ingested.root)]) == 0
    assert "owlv2:owlv2:" in capsys.readouterr().out


def test_cli_errors_exit_2_with_one_line(ingested, tiny_models, capsys):
    base = ["--warehouse", str(ingested.root)]
    assert main(["embed", *base]) == 2
    assert "--dataset is required" in capsys.readouterr().err
    detector = ["--detector", tiny_models["owlvit"]]
    assert main(["embed", *base, "--dataset", "demo", *detector, "--clip", "zsbr-tests/no-such-clip"]) == 2
    err = capsys.readouterr().err  # unreachable hub, or (with network) no such model: both name it
    assert err.startswith("zsbr: error: model 'zsbr-tests/no-such-clip'") and "directory" in err
    assert main(["embed", *base, "--fill-missing-crops"]) == 2
    assert "--task" in capsys.readouterr().err


def test_job_falls_back_to_tiny_models_and_says_so(ingested, tiny_models, tmp_path, capsys):
    config = tmp_path / "embed.toml"
    fallback = tmp_path / "fallback"
    config.write_text(
        f'offline_fallback = "{fallback}"\n[defaults]\ndetector = "zsbr-tests/no-such-owlvit"\n'
        f'clip = "{tiny_models["clip"]}"\n[[run]]\ndataset = "demo"\ntop_k = 2\nk_crop = 1\n'
    )
    job = load_job()
    assert job.main(["--config", str(config), "--warehouse", str(ingested.root)]) == 0
    captured = capsys.readouterr()
    assert "FALLING BACK" in captured.err and "meaningless" in captured.out
    assert rows(ingested, "SELECT DISTINCT detector_key FROM boxes")[0][0].startswith("owlvit:owlvit:")

    config.write_text(config.read_text().replace(f'offline_fallback = "{fallback}"', 'offline_fallback = ""'))
    assert job.main(["--config", str(config), "--warehouse", str(ingested.root)]) == 2
    assert "zsbr-tests/no-such-owlvit" in capsys.readouterr().err


def test_the_job_hashes_each_model_once(ingested, tiny_models, tmp_path, capsys):
    from zsbr.models import loading

    config = tmp_path / "embed.toml"
    config.write_text(
        f'[[run]]\ndataset = "demo"\ndetector = "{tiny_models["owlvit"]}"\nclip = "{tiny_models["clip"]}"\n'
        "top_k = 2\nk_crop = 1\n"
    )
    loading._hash_files.cache_clear()
    assert load_job().main(["--config", str(config), "--warehouse", str(ingested.root)]) == 0
    assert "3 computed" in capsys.readouterr().out
    # resolved by the job, the embed and the model builder, hashed once each: detector, clip
    assert loading._hash_files.cache_info().misses == 2
