import dataclasses
import json
import tomllib

import pytest

from zsbr.errors import ZsbrError
from zsbr.train.config import DEFAULT_CONFIG_PATH, TrainConfig, build_config


def test_shipped_config_is_robomimic_bc_rnn_gmm():
    config = build_config("d", "all")
    assert config.data.seq_length == 10
    assert (config.policy.rnn_type, config.policy.rnn_layers, config.policy.rnn_hidden) == ("LSTM", 2, 400)
    assert (config.policy.gmm_modes, config.policy.min_std, config.policy.std_activation) == (5, 1e-4, "softplus")
    assert config.policy.low_noise_eval and config.policy.mlp_dims == ()
    assert (config.optim.lr, config.optim.batch_size) == (1e-4, 100)
    assert config.eval.horizon == 400 and config.rnn_reset_every == 10
    # the file states exactly the dataclass defaults
    assert build_config("d", "all") == TrainConfig(dataset="d", selection="all")


def test_command_line_bounds_replace_the_file():
    config = build_config("d", "all", steps=7)
    assert (config.run.steps, config.run.epochs) == (7, 0)
    config = build_config("d", "all", epochs=3)
    assert (config.run.steps, config.run.epochs) == (0, 3)


def test_saved_config_round_trips(tmp_path):
    config = build_config("d", "retrieved", task="nut_assembly", steps=5)
    config.save(tmp_path / "config.json")
    assert TrainConfig.load(tmp_path / "config.json") == config


@pytest.mark.parametrize(
    "spec, message",
    [
        ({"policy": {"rnn_hiden": 3}}, "rnn_hiden"),
        ({"optimizer": {}}, "optimizer"),
        ({"policy": {"gmm_modes": 0}}, "gmm_modes"),
        ({"run": {"steps": 0, "epochs": 0}}, "bound the run"),
        ({"dataset": "x"}, "command line"),
    ],
)
def test_bad_config_files_are_errors(tmp_path, spec, message):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(spec))
    with pytest.raises(ZsbrError, match=message):
        build_config("d", "all", config_path=path)


def test_task_goes_with_retrieved_only():
    with pytest.raises(ZsbrError, match="needs --task"):
        build_config("d", "retrieved")
    with pytest.raises(ZsbrError, match=r"--task applies to --selection retrieved \| segments \| prefixes only"):
        build_config("d", "all", task="nut_assembly")
    assert DEFAULT_CONFIG_PATH.is_file()


def test_short_budget_config_changes_only_what_it_says():
    short = build_config("d", "all", config_path=DEFAULT_CONFIG_PATH.with_name("bc_rnn_gmm_short.toml"))
    default = build_config("d", "all")
    assert short.policy == default.policy and short.eval == default.eval
    assert short.data.normalize_obs and short.optim.lr == 1e-3 and short.run.steps == 1000


def _default_of(section_class, name):
    field = {f.name: f for f in dataclasses.fields(section_class)}[name]
    return field.default_factory() if field.default is dataclasses.MISSING else field.default


def test_shipped_files_only_override_defaults():
    """A shipped config sets a field only to change it: each default lives in zsbr/train/config.py alone."""
    sections = {f.name: f.type for f in dataclasses.fields(TrainConfig)}
    defaults = TrainConfig(dataset="d", selection="all")
    for path in sorted(DEFAULT_CONFIG_PATH.parent.glob("*.toml")):
        for section, values in tomllib.loads(path.read_text()).items():
            section_class = type(getattr(defaults, section))
            for name, value in values.items():
                default = _default_of(section_class, name)
                same = tuple(value) == tuple(default) if isinstance(value, list) else value == default
                assert not same, f"{path.name} [{section}] {name} = {value!r} repeats the default ({sections[section]})"


def test_default_file_names_every_field():
    """bc_rnn_gmm.toml lists what a config file can set: exactly the sections' fields."""
    listed, section = {}, None
    for line in DEFAULT_CONFIG_PATH.read_text().splitlines():
        words = line.lstrip("#").replace(",", " ").split()
        if words and words[0].startswith("[") and line.startswith("#   ["):
            section = words[0].strip("[]")
            listed[section] = set(words[1:])
        elif section and line.startswith("#      ") and not line.lstrip("# ").startswith("("):
            listed[section] |= set(words)
    defaults = TrainConfig(dataset="d", selection="all")
    expected = {
        f.name: {g.name for g in dataclasses.fields(getattr(defaults, f.name))}
        for f in dataclasses.fields(TrainConfig)
        if dataclasses.is_dataclass(getattr(defaults, f.name))
    }
    assert listed == expected
