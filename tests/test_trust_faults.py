"""Issue 10 (trust): a build killed at random points of publishing never leaves a map that a reader
takes for a good one, and malformed artifacts and tool calls give one-line errors, no traceback.

The counts (faults and bad inputs tried, all survived) are printed: ``pytest -s`` shows them.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from pipeline_helpers import procedural_scene

from tagmap.cli import main
from tagmap.driver import build_map
from tagmap.errors import InputError, TagmapError
from tagmap.mapdir import artifacts, integrity, publish, workspace
from tagmap.stages import STAGES, run_hash, stage_hashes, stage_module
from tagmap.stages.options import BuildOptions
from tagmap.tools import TagMapTools

N_FAULT_SEEDS = 40


@pytest.fixture(scope="module")
def two_builds(tmp_path_factory):
    """One scene built with two configurations: OUT A (published A), B's stage folders beside it."""
    root = tmp_path_factory.mktemp("faults")
    scene = procedural_scene(root / "scene", seed=7, n_rooms=2, n_frames=8)
    opts_a = BuildOptions.from_flat(tagger_threads=1)
    opts_b = BuildOptions.from_flat(tagger_threads=1, min_depth_m=0.3, graph_radius_m=3.0)
    out_a, out_b = root / "a", root / "b"
    build_map(scene, out_a, opts_a, note=lambda m: None)
    build_map(scene, out_b, opts_b, note=lambda m: None)
    return scene, out_a, out_b, opts_a, opts_b


def _outputs(out, scene, opts):
    hashes = stage_hashes(scene, opts.stages())
    outs = {s: stage_module(s).read(workspace.stage_dir(out, s, hashes[s])) for s in STAGES}
    return outs, hashes, run_hash(hashes)


def _read_everything(d):
    """What readers see: (run hash, n tags) of a consistent map, or the one-line refusal."""
    try:
        tools = TagMapTools.open(d)
        tm = artifacts.load_map(d)
        graph = artifacts.read_pose_graph(d)
        proposals = artifacts.read_proposals(d / artifacts.PROPOSALS_FILE)
    except InputError as exc:
        return None, str(exc)
    runs = {tm.run_hash, tools.tag_map.run_hash, integrity.run_hash_of(proposals)}
    runs |= {integrity.run_hash_of(t) for t in graph or ()}
    assert len(runs) == 1, runs  # every table of one build
    return runs.pop(), len(tm)


def test_kill_at_random_points_of_publishing(two_builds, tmp_path, capsys):
    scene, out_a, out_b, opts_a, opts_b = two_builds
    _, _, run_a = _outputs(out_a, scene, opts_a)
    expected = {run_a: _read_everything(out_a)[1]}
    steps: list[str] = []
    original_step = publish._step
    publish._step = steps.append  # record the named points of one publish
    try:
        probe = tmp_path / "probe"
        shutil.copytree(out_a, probe, symlinks=True)
        shutil.copytree(out_b / "stages", probe / "stages", dirs_exist_ok=True)
        outs_b, hashes_b, run_b = _outputs(probe, scene, opts_b)
        publish.publish_map(probe, scene, outs_b, opts_b.to_dict(), hashes_b, run_b, prune=False)
    finally:
        publish._step = original_step
    expected[run_b] = _read_everything(probe)[1]
    assert len(steps) >= 10, steps
    rng = random.Random(10)
    outcomes = {"old": 0, "new": 0, "refused": 0}
    for seed in range(N_FAULT_SEEDS):
        d = tmp_path / f"seed{seed}"
        shutil.copytree(out_a, d, symlinks=True)
        shutil.copytree(out_b / "stages", d / "stages", dirs_exist_ok=True)
        outs_b, hashes_b, run_b = _outputs(d, scene, opts_b)
        kill_at = steps[seed % len(steps)] if seed < len(steps) else rng.choice(steps)
        pid = os.fork()
        if pid == 0:  # the build: SIGKILLed at the chosen point of publishing
            try:

                def step(name, _at=kill_at):
                    if name == _at:
                        os.kill(os.getpid(), signal.SIGKILL)

                publish._step = step
                publish.publish_map(d, scene, outs_b, opts_b.to_dict(), hashes_b, run_b, prune=False)
            finally:
                os._exit(3)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, (kill_at, status)
        run, detail = _read_everything(d)
        if run is None:
            assert "\n" not in detail and "rebuild" in detail, detail
            outcomes["refused"] += 1
            assert not (publish.is_published(d, run_a) or publish.is_published(d, run_b))
            assert main(["verify", str(d)]) == 1
            assert "checks failed; rebuild it" in capsys.readouterr().out
        else:
            assert run in expected and detail == expected[run], (kill_at, run)
            outcomes["old" if run == run_a else "new"] += 1
            assert main(["verify", str(d)]) == 0
            assert capsys.readouterr().out.rstrip().endswith(": consistent")
        # the next build republishes: a consistent new map, and only our temporaries were removed
        (d / ".user-notes.tmp-keep").write_text("mine")
        publish.publish_map(d, scene, outs_b, opts_b.to_dict(), hashes_b, run_b, prune=False)
        assert _read_everything(d) == (run_b, expected[run_b])
        assert publish.is_published(d, run_b) and (d / ".user-notes.tmp-keep").exists()
        assert not [p for p in d.iterdir() if p.name.startswith(".") and ".tmp-" in p.name and "keep" not in p.name]
        shutil.rmtree(d)
    with capsys.disabled():
        print(f"\nfault injection: {N_FAULT_SEEDS} kills at {len(set(steps))} publishing points survived: {outcomes}")
    assert outcomes["refused"] > 0 and outcomes["old"] > 0 and sum(outcomes.values()) == N_FAULT_SEEDS


def test_kill_while_localize_all_republishes(tmp_path):
    """`tagmap localize --all` republishes proposals.parquet as part of the map: killed at any of its
    points, readers see the old map, the new one, or a one-line refusal."""
    from test_cli_core import small_map

    from tagmap.localization import LocalizationOptions, localize_all

    good = tmp_path / "good"
    artifacts.save_map(good, small_map(), artifacts.build_manifest())
    assert main(["localize", str(good), "--all"]) == 0
    old_run = artifacts.read_manifest(good / "manifest.json")["run_hash"]
    params = LocalizationOptions(voxel_size_m=0.3)
    table = localize_all(small_map(), params)
    steps: list[str] = []
    original_step = publish._step
    publish._step = steps.append
    try:
        probe = tmp_path / "probe"
        shutil.copytree(good, probe)
        publish.republish_proposals(probe, table, params)
    finally:
        publish._step = original_step
    new_run = artifacts.read_manifest(probe / "manifest.json")["run_hash"]
    outcomes = {"old": 0, "new": 0, "refused": 0}
    for kill_at in steps:
        d = tmp_path / f"k-{len(outcomes)}-{sum(outcomes.values())}"
        shutil.copytree(good, d)
        pid = os.fork()
        if pid == 0:
            try:

                def step(name, _at=kill_at):
                    if name == _at:
                        os.kill(os.getpid(), signal.SIGKILL)

                publish._step = step
                publish.republish_proposals(d, table, params)
            finally:
                os._exit(3)
        _, status = os.waitpid(pid, 0)
        assert os.WIFSIGNALED(status), kill_at
        try:
            tools = TagMapTools.open(d)
        except InputError as exc:
            assert "\n" not in str(exc) and "rebuild" in str(exc)
            outcomes["refused"] += 1
            continue
        run = tools.tag_map.run_hash
        assert run in (old_run, new_run), kill_at
        outcomes["old" if run == old_run else "new"] += 1
    print(f"\nfault injection (localize --all): {len(steps)} kills survived: {outcomes}")
    assert outcomes["refused"] and outcomes["old"] and outcomes["new"]


def test_a_reader_during_publishing_waits_and_gets_the_new_map(two_builds, tmp_path):
    """A reader that meets a half-replaced map while the build is publishing (its lock says so)
    waits for it and reads the new map, instead of refusing or mixing."""
    import time

    scene, out_a, out_b, opts_a, opts_b = two_builds
    d = tmp_path / "live"
    shutil.copytree(out_a, d, symlinks=True)
    shutil.copytree(out_b / "stages", d / "stages", dirs_exist_ok=True)
    outs_b, hashes_b, run_b = _outputs(d, scene, opts_b)
    reached = tmp_path / "reached"
    pid = os.fork()
    if pid == 0:
        try:

            def step(name):
                if name == "replaced tags.parquet":  # viewpoints and tags new, the rest old
                    reached.write_text("x")
                    time.sleep(1.5)

            publish._step = step
            publish.publish_map(d, scene, outs_b, opts_b.to_dict(), hashes_b, run_b, prune=False)
        finally:
            os._exit(0)
    try:
        while not reached.exists():
            time.sleep(0.01)
        assert integrity.publishing_now(d)
        started = time.monotonic()
        tools = TagMapTools.open(d)  # mixed right now: waits for the publish to finish
        assert time.monotonic() - started > 0.5
        assert tools.tag_map.run_hash == run_b and tools.has_published_proposals
    finally:
        os.waitpid(pid, 0)
    assert _read_everything(d)[0] == run_b


def test_second_build_of_a_running_out_fails_naming_it(two_builds, tmp_path):
    import socket
    import subprocess

    from tagmap.mapdir import buildlock

    scene, out_a, _, opts_a, opts_b = two_builds
    out = tmp_path / "out"
    shutil.copytree(out_a, out, symlinks=True)
    sleeper = subprocess.Popen(["sleep", "60"])
    try:
        other = buildlock.Owner.this_process(pid=sleeper.pid)
        buildlock.acquire(out, "someotherrun", other)
        with pytest.raises(buildlock.BuildLockedError, match=rf"pid {sleeper.pid}@{socket.gethostname()}"):
            build_map(scene, out, opts_b, note=lambda m: None)
        assert workspace.read_build_status(out)["status"] == "ok"  # the running build's OUT untouched
    finally:
        sleeper.kill()
        sleeper.wait()
    # its process is dead now: the registration is stale and the build goes on
    build_map(scene, out, opts_b, note=lambda m: None)
    assert publish.is_published(out, run_hash(stage_hashes(scene, opts_b.stages())))
    assert buildlock.holders(out) == []


# --- fuzz: malformed artifacts ----------------------------------------------------------------------
def _mutants(rng):
    """(name, function(table) -> table or bytes) of malformed viewpoints / tags files."""
    big = 2**30

    def set_col(name, values, typ=None):
        def f(t):
            i = t.schema.get_field_index(name)
            arr = pa.array(values(t.num_rows), type=typ)
            return t.set_column(i, pa.field(name, arr.type), arr)

        return f

    def meta(value):
        return lambda t: t.replace_schema_metadata({b"tagmap": value})

    def pose(fn):
        def f(t):
            T = np.array(t.column("T_world_cam").to_pylist(), dtype=np.float64)
            fn(T)
            return set_col("T_world_cam", lambda n: [list(r) for r in T], pa.list_(pa.float64()))(t)

        return f

    viewpoints = [
        ("width 2^30", set_col("width", lambda n: [big] * n, pa.int32())),
        ("height -1", set_col("height", lambda n: [-1] * n, pa.int32())),
        ("fx 0", set_col("fx", lambda n: [0.0] * n, pa.float64())),
        ("fy NaN", set_col("fy", lambda n: [float("nan")] * n, pa.float64())),
        ("cx inf", set_col("cx", lambda n: [float("inf")] * n, pa.float64())),
        ("fx as strings", set_col("fx", lambda n: ["two hundred"] * n)),
        ("width as strings", set_col("width", lambda n: ["wide"] * n)),
        ("poses as strings", set_col("T_world_cam", lambda n: ["identity"] * n)),
        ("poses of 15 numbers", set_col("T_world_cam", lambda n: [[0.0] * 15] * n, pa.list_(pa.float64()))),
        ("poses NaN", pose(lambda T: T.__setitem__((0, 0), float("nan")))),
        ("poses scaled", pose(lambda T: T.__setitem__((1, 0), T[1, 0] * 3))),
        ("poses sheared", pose(lambda T: T.__setitem__((0, 1), 0.7))),
        ("poses far away", pose(lambda T: T.__setitem__((0, 3), 1e12))),
        ("poses bottom row", pose(lambda T: T.__setitem__((0, 12), 1.0))),
        ("near -1", set_col("near_m", lambda n: [-1.0] * n, pa.float32())),
        ("far -inf", set_col("far_m", lambda n: [-float("inf")] * n, pa.float32())),
        ("viewpoint ids null", set_col("viewpoint_id", lambda n: [None] * n, pa.string())),
        ("metadata not JSON", meta(b"{not json")),
        ("metadata a list", meta(b"[1, 2]")),
        ("schema_version v2", meta(json.dumps({"artifact": "viewpoints", "schema_version": "v2"}).encode())),
        ("schema_version 99.0", meta(json.dumps({"artifact": "viewpoints", "schema_version": "99.0"}).encode())),
        ("schema_version huge", meta(json.dumps({"artifact": "viewpoints", "schema_version": "9" * 400}).encode())),
        ("artifact tags", meta(json.dumps({"artifact": "tags", "schema_version": "1.0"}).encode())),
        ("run_hash a number", meta(json.dumps({"artifact": "viewpoints", "run_hash": 7}).encode())),
        ("metadata binary", meta(b"\xff\xfe\x00")),
        ("no width column", lambda t: t.drop_columns(["width"])),
        ("no rows", lambda t: t.slice(0, 0)),
    ]
    tags = [
        ("confidence 7", set_col("confidence", lambda n: [7.0] * n, pa.float32())),
        ("tag empty", set_col("tag", lambda n: [""] * n)),
        ("tag null", set_col("tag", lambda n: [None] * n, pa.string())),
        ("viewpoint unknown", set_col("viewpoint_id", lambda n: ["nowhere"] * n)),
        ("confidence strings", set_col("confidence", lambda n: ["high"] * n)),
        ("tags metadata not JSON", meta(b"}")),
    ]
    raw = [
        ("empty file", lambda b: b""),
        ("truncated", lambda b: b[: len(b) // 2]),
        ("not parquet", lambda b: b"PAR1 hello"),
        ("footer only", lambda b: b[-64:]),
    ]
    for k in range(12):  # random byte flips (a damaged disk, a bad copy)
        pos = rng.randrange(8, 10_000)
        raw.append(
            (
                f"flip {k}",
                lambda b, pos=pos: b[: pos % len(b)] + bytes([b[pos % len(b)] ^ 0xFF]) + b[pos % len(b) + 1 :],
            )
        )
    return viewpoints, tags, raw


def _one_line_error(capsys, rc):
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if "error" in line]
    assert rc == 2 and len(errors) == 1, err
    return errors[0]


def _proposal_mutants():
    def set_col(name, fn):
        def f(t):
            i = t.schema.get_field_index(name)
            col = t.column(name).to_pylist()
            arr = pa.array(fn(col), type=t.schema.field(name).type)
            return t.set_column(i, t.schema.field(name), arr)

        return f

    return [
        ("xmin > xmax", set_col("xmin", lambda c: [v + 100.0 for v in c])),
        ("box NaN", set_col("ymax", lambda c: [float("nan")] * len(c))),
        ("level 2", set_col("level", lambda c: [2.0] * len(c))),
        ("id without #", set_col("proposal_id", lambda c: ["mug"] * len(c))),
        ("ids repeated", set_col("proposal_id", lambda c: [c[0]] * len(c))),
        ("votes -1", set_col("votes", lambda c: [-1] * len(c))),
    ]


def test_fuzz_malformed_artifacts(tmp_path, capsys):
    """Every malformed file, in a map without a manifest (another tool's) and in one whose manifest
    lists the files' hashes: tags / localize / info exit 2 with one line naming the file, and
    TagMapTools.open raises one TagmapError; never a traceback."""
    from tagmap.localization import localize_all

    viewpoints, tags, raw = _mutants(random.Random(3))
    counts = {"tried": 0, "refused": 0, "valid": 0}
    cases = [("viewpoints.parquet", n, f, "table") for n, f in viewpoints]
    cases += [("tags.parquet", n, f, "table") for n, f in tags]
    cases += [("proposals.parquet", n, f, "table") for n, f in _proposal_mutants()]
    cases += [(file, n, f, "bytes") for file in ("viewpoints.parquet", "tags.parquet") for n, f in raw]
    for with_manifest in (False, True):
        good = tmp_path / f"good{int(with_manifest)}"
        from test_cli_core import small_map

        artifacts.save_map(good, small_map(), artifacts.build_manifest() if with_manifest else None)
        artifacts.write_proposals(good / "proposals.parquet", localize_all(small_map()))
        if with_manifest:
            artifacts.save_map(good, small_map())  # the manifest lists proposals.parquet too
            manifest = artifacts.read_manifest(good / "manifest.json")
            manifest["files"]["proposals.parquet"] = integrity.file_entry(good / "proposals.parquet")
            artifacts.write_manifest(good / "manifest.json", manifest)
        for i, (file, name, mutate, kind) in enumerate(cases):
            d = tmp_path / f"m{int(with_manifest)}-{i}"
            shutil.copytree(good, d)
            if kind == "table":
                pq.write_table(mutate(pq.read_table(d / file)), d / file)
            else:
                (d / file).write_bytes(mutate((d / file).read_bytes()))
            # without a manifest, a flip in padding or an empty map can still be a valid map
            may_be_valid = not with_manifest and (name == "no rows" or name.startswith("flip"))
            for argv in (["tags", str(d)], ["localize", str(d), "mug", "--json"], ["info", str(d)]):
                counts["tried"] += 1
                rc = main(argv)
                if rc == 0 and (may_be_valid or (file == "proposals.parquet" and argv[0] != "localize")):
                    capsys.readouterr()
                    counts["valid"] += 1
                    continue
                line = _one_line_error(capsys, rc)
                assert str(d) in line, (name, line)
                counts["refused"] += 1
            counts["tried"] += 1
            try:
                TagMapTools.open(d)
                assert may_be_valid, (name, with_manifest)
                counts["valid"] += 1
            except TagmapError as exc:
                assert "\n" not in str(exc)
                counts["refused"] += 1
            shutil.rmtree(d)
    print(
        f"\nfuzz artifacts: {len(cases)} malformed files x 2 map kinds, {counts['tried']} reads: "
        f"{counts['refused']} refused with one line, {counts['valid']} still valid maps, 0 tracebacks"
    )
    assert counts["refused"] >= 300


class _maybe:
    def __enter__(self):
        return self

    def __exit__(self, typ, exc, tb):
        return typ is None or issubclass(typ, TagmapError)


# --- fuzz: tool calls -------------------------------------------------------------------------------
def _random_value(rng, depth=0):
    kinds = ["str", "num", "nan", "inf", "int", "none", "bool", "list", "dict", "deep", "huge"]
    k = rng.choice(kinds if depth < 3 else kinds[:7])
    if k == "str":
        return rng.choice(["mug", "MUG ", "sofa#0", "mug#99", "", "\x00", "a" * 5000, "#", "😀", "sofa#-1"])
    if k == "num":
        return rng.uniform(-1e3, 1e3)
    if k == "nan":
        return float("nan")
    if k == "inf":
        return rng.choice([float("inf"), -float("inf")])
    if k == "int":
        return rng.choice([0, -1, 10**30, 2**63])
    if k == "none":
        return None
    if k == "bool":
        return rng.random() < 0.5
    if k == "list":
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(0, 5))]
    if k == "dict":
        return {rng.choice(["tag", "a", "b", "point", "k"]): _random_value(rng, depth + 1) for _ in range(3)}
    if k == "deep":
        v: object = 1
        for _ in range(rng.choice([50, 3000])):
            v = [v]
        return v
    return list(range(rng.choice([3, 100_000])))


def test_fuzz_tool_calls():
    from test_tools import boxes_table, viewpoints

    from tagmap.tag_map import TagMap
    from tagmap.viewpoints import look_at

    vt = viewpoints([look_at([0, 0, 0], [1, 0, 0]), look_at([2, -2, 0], [0, 1, 0]), look_at([50, 50, 0], [1, 0, 0])])
    tm = TagMap.from_dict(vt, {"mug": ["v0", "v1"], "sofa": ["v2"], "coffee table": ["v0", "v2"]})
    proposals = boxes_table(
        {"mug#0": [0, 0, 0, 1, 1, 1], "sofa#0": [3, 0, 0, 4, 1, 1], "coffee table#0": [0.5, 0.5, 0.5, 2, 2, 2]}
    )
    tools = TagMapTools(tm, proposals)
    rng = random.Random(5)
    schemas = tools.tool_schemas(True, True)
    names = [s["function"]["name"] for s in schemas] + ["nope", "", "__init__", "call"]
    params = {s["function"]["name"]: list(s["function"]["parameters"].get("properties", {})) for s in schemas}
    tried = 0

    def strict(text):
        return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))

    for _ in range(600):
        name = rng.choice(names)
        keys = params.get(name, []) + ["extra"]
        args: object = {k: _random_value(rng) for k in rng.sample(keys, rng.randrange(0, len(keys) + 1))}
        if rng.random() < 0.25:
            try:
                text = json.dumps(args, allow_nan=True)
            except RecursionError:  # the deep values: as text they are deep too
                text = "[" * 5000 + "]" * 5000
            args = rng.choice([text, "[" * 100_000, "{", "null", "[]", "1e999", "NaN", None])
        tried += 1
        result = tools.call(name, args)
        assert isinstance(result, dict)
        text = tools.call_json(name, args)
        assert isinstance(strict(text), dict)
    for args in ({"tag": ["a"]}, {"tag": {"x": 1}}, "[" * 50_000 + "]" * 50_000, {"tag": [[[[[]]]]] * 3}):
        tried += 1
        assert "error" in tools.call("localize_tag", args) or tools.call("localize_tag", args).get("found") is False
    print(f"\nfuzz tool calls: {tried} calls, every one a strict-JSON result, 0 exceptions")
