"""Issue 32, items 2 and 3: a manifest is self-contained, and every read path is pinned by ``content_sha256``.

A shard is rewritten with zarr itself (so every codec checksum is valid) together with every checksum except the
content hash: the shard's own checksum in the manifest, and in the second case also the whole array's. Every read
path then refuses in one line, through the CLI where there is one: ``Dataset.array`` and the other reads,
the three torch datasets (``ShardStream`` included, whose per-shard checks are proven once when it is made),
``mango-learn fit``, ``mango-data export`` in each format and ``validate``. A manifest that names a file or a
module to load (``params.factorization = FILE.toml:NAME`` without the recorded definition, a ``dataset.env`` that
gymnasium would import a module for), with its ``content_sha256`` recomputed, is refused without opening anything.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr
from click.testing import CliRunner

import mango_data
from mango_data import files
from mango_data.cli import cli as data_cli
from mango_data.convert.entities import EntityOptions, convert_entities
from mango_data.convert.joint import ConvertOptions, convert
from mango_data.errors import MangoError
from mango_data.format import spec as fmt
from mango_learn.cli import cli as learn_cli
from tests import helpers

TINY = ["--steps", "2", "--batch-size", "8", "--hidden", "8", "--log-every", "1"]
TAMPERED = "shard-00001.zarr"


def run(cli, *args) -> tuple[int, str]:
    """A command in this process, as users run it: its exit code and output (another exception fails the test)."""
    r = CliRunner().invoke(cli, [str(a) for a in args])
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise r.exception
    return r.exit_code, r.output


def refused(cli, *args, prefix: str = "Error:") -> str:
    """Exit 1, no traceback, exactly one ``prefix`` line: that line."""
    status, output = run(cli, *args)
    lines = [line for line in output.splitlines() if line.startswith(prefix)]
    assert status == 1 and len(lines) == 1 and "Traceback" not in output, output
    return lines[0]


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).data).hexdigest()


@pytest.fixture(scope="module")
def joint(tmp_path_factory, antmaze_npz):
    """The simulated antmaze file (6 episodes x 61 rows) converted under 2x4 into 3 shards of 2 episodes."""
    out = tmp_path_factory.mktemp("pin") / "ant"
    convert(antmaze_npz, out, ConvertOptions("2x4", shard_rows=122))
    assert len(mango_data.open(str(out)).shards) == 3
    return out


@pytest.fixture(scope="module")
def manipulation(tmp_path_factory):
    """A two-arm RoboFactory dataset (episodes of 6, 8 and 5 rows), one episode per shard."""
    root = tmp_path_factory.mktemp("pin-dp")
    src = helpers.maniskill_h5(root / "LiftBarrier-rf.h5", [5, 7, 4], height=16, width=16)
    convert_entities([str(src)], root / "ds", EntityOptions(image_size=16, workers=1, shard_rows=8))
    assert len(mango_data.open(str(root / "ds")).shards) == 3
    return root / "ds"


def tamper(src: Path, out: Path, name: str, whole: bool) -> Path:
    """A copy of ``src`` whose shard 1 holds other values of ``name`` (written by zarr, codec checksums valid),
    with the shard's checksum in the manifest made to match and, ``whole``, the whole array's too: every checksum
    but ``content_sha256``."""
    shutil.copytree(src, out)
    stored = zarr.open_array(str(out / "shards" / TAMPERED / name), mode="r+")
    values = stored[...]
    values[0] = values[0] + 1
    stored[...] = values
    path = out / fmt.MANIFEST
    m = json.loads(path.read_text())
    m["shards"][1]["arrays"][name]["sha256"] = sha(values)
    if whole:
        parts = [zarr.open_array(str(out / s["path"] / name), mode="r")[...] for s in m["shards"]]
        m["arrays"][name]["sha256"] = sha(np.concatenate(parts))
    path.write_text(json.dumps(m, indent=1))
    assert m["content_sha256"] == json.loads((src / fmt.MANIFEST).read_text())["content_sha256"]
    return out


WHOLE = pytest.mark.parametrize("whole", [False, True], ids=["shard-checksum", "every-checksum"])


def expected(whole: bool, name: str) -> str:
    """What the refusal says: the stored values are not the pinned ones, or the manifest is not the pinned one."""
    return "content_sha256 does not match" if whole else f"array {name} does not match the manifest's checksum"


@WHOLE
def test_the_python_reads_refuse_a_rewritten_shard(joint, tmp_path, whole):
    ds = mango_data.open(str(tamper(joint, tmp_path / "ds", "data/state", whole)))
    reads = [
        lambda: ds.array("data/state"),
        lambda: ds.episodes_array("data/state", np.array([0])),  # episode 0 lies in the intact shard 0
        lambda: ds.episode(0),
        lambda: ds.shard_array(ds.shards[0], "data/state"),  # an intact shard of a tampered array
        lambda: ds.shard_array(ds.shards[1], "data/state"),
    ]
    for read in reads:
        with pytest.raises(MangoError) as info:
            read()
        assert expected(whole, "data/state") in str(info.value) and "\n" not in str(info.value)


@WHOLE
def test_the_torch_datasets_refuse_a_rewritten_shard_before_any_item(joint, tmp_path, whole):
    from mango_data.torch import ShardStream, TransitionDataset, WindowDataset

    path = tamper(joint, tmp_path / "ds", "data/state", whole)
    made = [lambda: TransitionDataset(path), lambda: WindowDataset(path, 4, view="joint"),
            lambda: ShardStream(path, shuffle=False), lambda: ShardStream(path, horizon=4, shuffle=True)]  # fmt: skip
    for make in made:
        with pytest.raises(MangoError, match=expected(whole, "data/state")):
            make()


def test_a_shard_stream_of_an_intact_dataset_checks_its_shards_against_proven_checksums(joint):
    from mango_data.torch import ShardStream

    stream = ShardStream(joint, shuffle=False, valid_only=False)
    ds = mango_data.open(str(joint))
    assert stream.pinned == {(k, n): s.arrays[n]["sha256"] for k, s in enumerate(ds.shards) for n in
                             ("data/state", "data/action", "data/valid", "data/goal", "data/goal_index",
                              "data/reward", fmt.EPISODE_ENDS)}  # fmt: skip
    rows = [int(item["row"]) for item in stream]
    assert rows == list(range(ds.num_rows))
    state = ds.array("data/state")
    assert np.array_equal(next(iter(stream))["obs"][0].numpy(), state[0, list(ds.agents[0].obs_columns)])


@WHOLE
def test_fit_refuses_a_rewritten_shard(joint, tmp_path, whole):
    path = tamper(joint, tmp_path / "ds", "data/state", whole)
    line = refused(learn_cli, "fit", "gcmbc", path, "--out", tmp_path / "run", *TINY)
    assert expected(whole, "data/state") in line
    assert not (tmp_path / "run").exists()


@WHOLE
@pytest.mark.parametrize("how", ["mcap", "lerobot", "minari"])
@pytest.mark.parametrize("episodes", [None, "0"], ids=["all", "episode-0"])
def test_export_refuses_a_rewritten_shard(joint, tmp_path, whole, how, episodes):
    if how == "minari":
        pytest.importorskip("h5py")
    path = tamper(joint, tmp_path / "ds", "data/state", whole)
    out = tmp_path / {"mcap": "x.mcap", "lerobot": "out", "minari": "out-v0"}[how]
    more = ["--episodes", episodes] if episodes else []
    line = refused(data_cli, "export", path, "--format", how, "--out", out, *more)
    assert expected(whole, "data/state") in line, line
    assert not out.exists() and not [p.name for p in tmp_path.iterdir() if p.name not in ("ds",)]


@WHOLE
def test_the_dp_zarr_export_refuses_a_rewritten_shard(manipulation, tmp_path, whole):
    name = "data/agents/0/action"
    path = tamper(manipulation, tmp_path / "ds", name, whole)
    line = refused(data_cli, "export", path, "--format", "dp-zarr", "--out", tmp_path / "dp")
    assert expected(whole, name) in line
    assert not (tmp_path / "dp").exists()


@WHOLE
def test_validate_refuses_a_rewritten_shard(joint, tmp_path, whole):
    path = tamper(joint, tmp_path / "ds", "data/state", whole)
    status, output = run(data_cli, "validate", str(path))
    problems = [line for line in output.splitlines() if line.startswith("invalid:")]
    assert status == 1 and len(problems) == 1 and "Traceback" not in output, output
    # the shard's values no longer hash to the whole array's checksum, or (every checksum rewritten) no longer
    # give the agents' observations derived from them
    assert "logical array data/state does not match" in problems[0] or "is not data/state[:, " in problems[0]
    status, output = run(data_cli, "validate", "--deep", str(path))  # --deep names the first bad row
    assert status == 1 and "Traceback" not in output, output
    assert f"{TAMPERED}/data/agents/0/obs: first bad row 122 (row 0 of the shard)" in output, output


def test_the_intact_copies_read_and_export(joint, manipulation, tmp_path):
    """The fixtures themselves pass every path above (so the refusals come from the rewrite)."""
    for how in ("mcap", "lerobot"):
        status, output = run(data_cli, "export", joint, "--format", how, "--out", tmp_path / f"{how}.mcap"
                             if how == "mcap" else tmp_path / how, "--episodes", "0")  # fmt: skip
        assert status == 0, output
    status, output = run(data_cli, "export", manipulation, "--format", "dp-zarr", "--out", tmp_path / "dp")
    assert status == 0, output
    assert run(data_cli, "validate", str(joint))[0] == 0


# Item 2: a manifest is self-contained ------------------------------------------------------------------------------


@pytest.fixture
def no_file_opened(monkeypatch):
    """Every TOML read by path is recorded (a manifest must never make Mango read one)."""
    opened = []
    real = files.read_toml

    def read_toml(path, *args, **kwargs):
        opened.append(str(path))
        return real(path, *args, **kwargs)

    monkeypatch.setattr(files, "read_toml", read_toml)
    return opened


def repinned(path: Path, edit) -> Path:
    """``edit`` the manifest at ``path``, then recompute its ``content_sha256`` as a forger would."""
    m = json.loads((path / fmt.MANIFEST).read_text())
    edit(m)
    m["content_sha256"] = fmt.manifest_content_sha256(m)
    (path / fmt.MANIFEST).write_text(json.dumps(m, indent=1))
    return path


def same_agents_file(path: Path, manifest: dict) -> Path:
    """A user factorization file (the documented ``body = "ant"`` extension) whose agents are the dataset's own, so
    a reader that used it would find everything consistent."""
    agents = ",\n".join(f'  {{ name = "{a["name"]}", joints = {json.dumps(a["joints"])} }}' for a in manifest["agents"])
    path.write_text(f'body = "ant"\n\n[factorizations.mine]\nagents = [\n{agents},\n]\n')
    return path


def test_a_factorization_named_by_file_is_refused_without_opening_it(joint, tmp_path, no_file_opened):
    ds = tmp_path / "ds"
    shutil.copytree(joint, ds)
    toml = same_agents_file(tmp_path / "mine.toml", json.loads((ds / fmt.MANIFEST).read_text()))
    from mango_data.factorization import load_factorization

    assert load_factorization(f"{toml}:mine").agent_columns  # the file is a usable factorization
    no_file_opened.clear()

    def name_the_file(m):
        m["params"]["factorization"] = f"{toml.resolve()}:mine"
        m["params"].pop("factorization_definition", None)

    repinned(ds, name_the_file)
    message = f"params.factorization '{toml.resolve()}:mine' names a file and params.factorization_definition is " \
              "missing; a manifest must record its factorization (Mango never opens a file a manifest names)"
    assert message in refused(data_cli, "validate", ds, prefix="invalid:")
    assert message in refused(data_cli, "validate", ds, "--deep", prefix="invalid:")
    assert message in refused(data_cli, "inspect", ds)
    assert message in refused(learn_cli, "fit", "gcmbc", ds, "--out", tmp_path / "run", *TINY)
    assert not (tmp_path / "run").exists()
    with pytest.raises(MangoError, match=r"never opens a file a manifest names"):
        mango_data.open(str(ds))
    assert no_file_opened == []


def test_a_lerobot_export_whose_manifest_names_a_factorization_file_is_refused(joint, tmp_path, no_file_opened):
    assert run(data_cli, "export", joint, "--format", "lerobot", "--out", tmp_path / "lr")[0] == 0
    mark = tmp_path / "lr" / "meta" / "mango.json"
    m = json.loads(mark.read_text())
    toml = same_agents_file(tmp_path / "mine.toml", m["manifest"])
    m["manifest"]["params"]["factorization"] = f"{toml.resolve()}:mine"
    mark.write_text(json.dumps(m))
    line = refused(data_cli, "convert", tmp_path / "lr", "--out", tmp_path / "back")
    assert "names a file and params.factorization_definition is missing" in line, line
    assert not (tmp_path / "back").exists() and no_file_opened == []


def test_reading_the_manifest_never_resolves_a_factorization_by_a_file(joint):
    from mango_data.factorization import factorization_from_params

    params = json.loads((joint / fmt.MANIFEST).read_text())["params"]
    assert factorization_from_params(params).name == "2x4"  # a shipped one, from Mango's own files
    for name in ("/etc/passwd.toml:x", "relative.toml:2x4", "no-such-factorization"):
        with pytest.raises(MangoError, match=r"params\.factorization_definition is missing"):
            factorization_from_params({**params, "factorization": name}, "m")


def test_an_env_that_would_import_a_module_is_refused(joint, tmp_path, monkeypatch):
    (tmp_path / "planted_module.py").write_text("raise SystemExit('imported')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    ds = tmp_path / "ds"
    shutil.copytree(joint, ds)
    repinned(ds, lambda m: m["dataset"].update(env="planted_module:antmaze-medium-v0"))
    needle = "dataset.env 'planted_module:antmaze-medium-v0' holds ':'"
    assert needle in refused(data_cli, "plot", ds, "--out", tmp_path / "p.png")
    assert needle in refused(learn_cli, "fit", "gcmbc", ds, "--out", tmp_path / "run", *TINY)
    assert needle in refused(data_cli, "validate", ds, prefix="invalid:")
    assert "planted_module" not in sys.modules


def test_a_camera_name_that_would_leave_the_output_is_refused(manipulation, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(manipulation, ds)
    repinned(ds, lambda m: m["agents"][0].update(camera="../../outside"))
    needle = "agents[0].camera '../../outside' must be a single name"
    assert needle in refused(data_cli, "export", ds, "--format", "lerobot", "--out", tmp_path / "lr")
    assert needle in refused(data_cli, "validate", ds, prefix="invalid:")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def rewritten_mcap(src: Path, out: Path, edit) -> Path:
    """``src`` (a Mango MCAP export) copied record by record with the mcap library, its embedded manifest edited."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f_in, open(out, "wb") as f_out:
        reader, writer = make_reader(f_in), Writer(f_out)
        writer.start(profile="", library="test")
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema is not None and schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                               schemas.get(channel.schema_id, 0), channel.metadata)
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time,
                               message.sequence)  # fmt: skip
        for record in reader.iter_metadata():
            metadata = dict(record.metadata)
            if record.name == "mango":
                manifest = json.loads(metadata["manifest"])
                edit(manifest)
                metadata["manifest"] = json.dumps(manifest)
            writer.add_metadata(record.name, metadata)
        writer.finish()
    return out


def test_an_mcap_export_whose_manifest_names_a_factorization_file_is_refused(joint, tmp_path, no_file_opened):
    assert run(data_cli, "export", joint, "--format", "mcap", "--out", tmp_path / "x.mcap")[0] == 0
    toml = same_agents_file(tmp_path / "mine.toml", json.loads((joint / fmt.MANIFEST).read_text()))
    intact = rewritten_mcap(tmp_path / "x.mcap", tmp_path / "intact.mcap", lambda m: None)
    assert run(data_cli, "convert", intact, "--out", tmp_path / "back")[0] == 0  # the copy itself converts
    forged = rewritten_mcap(tmp_path / "x.mcap", tmp_path / "forged.mcap",
                            lambda m: m["params"].update(factorization=f"{toml.resolve()}:mine"))  # fmt: skip
    line = refused(data_cli, "convert", forged, "--out", tmp_path / "forged-back")
    assert "names a file and params.factorization_definition is missing" in line, line
    assert not (tmp_path / "forged-back").exists() and no_file_opened == []
