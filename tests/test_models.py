"""`tagmap models`: downloads through the real huggingface_hub client from a hub played on 127.0.0.1.

The fake hub (tests/fake_hub.py) serves the tiny reference RAM / RAM++ checkpoints of
shared/data/ram-reference with their tag lists and thresholds. They are registered as test
models through model specs in the temporary models folder (the built-in models keep their exact
full-size layout check: ``test_builtin_layout_check_is_exact_for_the_full_size_models``). Every
command runs in a subprocess with HF_ENDPOINT / HF_HOME / TAGMAP_MODELS pointing at temporary
places and a network guard (tests/netguard) that refuses and records any connection beyond
127.0.0.1; each test asserts that nothing was recorded.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from fake_hub import FakeHub
from pipeline_helpers import run_luigi, sevenscenes_subset

from tagmap.errors import InputError

REPO = Path(__file__).resolve().parents[1]
TAGMAP = str(Path(sys.executable).with_name("tagmap"))
NETGUARD = Path(__file__).resolve().parent / "netguard"
TOKEN = "hf_tagmap_test_token"
TINY_PLUS_REPO = "tagmap-test/tiny-ram-plus"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def vocabulary_files(config_path: Path) -> dict[str, bytes]:
    """The tiny model's tag list and thresholds as upstream writes them (one per line, no final newline)."""
    config = json.loads(config_path.read_text())
    return {
        "ram_tag_list.txt": "\n".join(config["tags"]).encode(),
        "ram_tag_list_threshold.txt": "\n".join(repr(float(t)) for t in config["thresholds"]).encode(),
    }


def repo_files(reference: Path, stem: str) -> dict[str, bytes]:
    config = reference / f"{stem}_config.json"
    return {
        f"{stem}.pth": (reference / f"{stem}.pth").read_bytes(),
        f"{stem}_config.json": config.read_bytes(),
        **vocabulary_files(config),
    }


def spec(
    name: str, tagger: str, repo_id: str, files: dict[str, bytes], checkpoint: str, repo_type: str = "model"
) -> dict:
    config = next(k for k in files if k.endswith("_config.json"))
    return {
        "name": name,
        "tagger": tagger,
        "title": f"tiny reference {tagger} (test)",
        "licence": "test data",
        "source": {"repo_id": repo_id, "filename": checkpoint, "repo_type": repo_type},
        "model_config": {"repo_file": config, "sha256": sha256(files[config])},
        "tag_list": {"repo_file": "ram_tag_list.txt", "sha256": sha256(files["ram_tag_list.txt"])},
        "thresholds": {
            "repo_file": "ram_tag_list_threshold.txt",
            "sha256": sha256(files["ram_tag_list_threshold.txt"]),
        },
    }


class Env:
    """A fake hub plus the folders and variables of one user's machine."""

    def __init__(self, root: Path, reference: Path) -> None:
        self.root = root
        self.reference = reference
        self.hub = FakeHub()
        self.models = root / "models"
        self.hf_home = root / "hf"
        self.netlog = root / "netguard.log"
        (self.models / "specs").mkdir(parents=True)
        self.plus_files = repo_files(reference, "tiny_ram_plus")
        self.hub.add_repo(TINY_PLUS_REPO, self.plus_files)
        self.add_spec(spec("tiny_ram_plus_test", "ram_plus", TINY_PLUS_REPO, self.plus_files, "tiny_ram_plus.pth"))
        self.hub.start()

    def add_spec(self, data: dict) -> None:
        (self.models / "specs" / f"{data['name']}.json").write_text(json.dumps(data))

    def environ(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if not k.startswith(("HF_", "TAGMAP_MODELS", "XDG_"))}
        env.update(
            HF_ENDPOINT=self.hub.endpoint,
            HF_HOME=str(self.hf_home),
            HF_TOKEN=TOKEN,
            HF_HUB_DISABLE_TELEMETRY="1",
            TAGMAP_MODELS=str(self.models),
            OMP_NUM_THREADS="1",
            PYTHONPATH=os.pathsep.join([str(NETGUARD), env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
            TAGMAP_NETGUARD_LOG=str(self.netlog),
            NO_PROXY="127.0.0.1,localhost",
        )
        env.update(extra)
        return env

    def tagmap(self, *args: str, timeout: float = 180, **extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [TAGMAP, *args], env=self.environ(**extra), cwd=self.root, capture_output=True, text=True, timeout=timeout
        )

    def record(self, name: str) -> dict:
        return json.loads((self.models / f"{name}.json").read_text())

    def assert_loopback_only(self) -> None:
        seen = self.netlog.read_text() if self.netlog.exists() else ""
        assert seen == "", f"connections beyond 127.0.0.1 were attempted:\n{seen}"

    def storage(self, repo_id: str, repo_type: str = "model") -> Path:
        return self.hf_home / "hub" / f"{repo_type}s--{repo_id.replace('/', '--')}"


@pytest.fixture(scope="module")
def ram_reference(shared_data) -> Path:
    return shared_data / "ram-reference"


@pytest.fixture(scope="module")
def downloaded(tmp_path_factory, ram_reference):
    """A machine on which tiny_ram_plus_test was downloaded once (shared by the read-only tests)."""
    env = Env(tmp_path_factory.mktemp("downloaded"), ram_reference)
    result = env.tagmap("models", "download", "tiny_ram_plus_test", TQDM_POSITION="-1")  # a bar without a TTY
    assert result.returncode == 0, result.stderr
    env.download_stderr = result.stderr
    yield env
    env.hub.stop()


@pytest.fixture
def fresh(tmp_path, ram_reference):
    env = Env(tmp_path, ram_reference)
    yield env
    env.hub.stop()


# ------------------------------------------------------------------------------- download


def test_download_goes_through_the_hub_cache_and_records_source_and_hashes(downloaded):
    env = downloaded
    data = env.plus_files["tiny_ram_plus.pth"]
    repo = env.hub.repos[("model", TINY_PLUS_REPO)]
    record = env.record("tiny_ram_plus_test")
    assert record["verification"]["ok"] is True
    assert record["checkpoint"]["sha256"] == sha256(data) and record["checkpoint"]["bytes"] == len(data)
    assert record["source"]["repo_id"] == TINY_PLUS_REPO and record["source"]["commit"] == repo.commit
    assert record["source"]["hub_etag"] == sha256(data) and record["source"]["endpoint"] == env.hub.endpoint
    # the checkpoint lives in huggingface_hub's cache layout: snapshots/<commit>/file -> blobs/<sha256>
    snapshot = env.storage(TINY_PLUS_REPO) / "snapshots" / repo.commit / "tiny_ram_plus.pth"
    assert Path(record["checkpoint"]["path"]) == snapshot
    assert (
        snapshot.is_symlink() and snapshot.resolve() == (env.storage(TINY_PLUS_REPO) / "blobs" / sha256(data)).resolve()
    )
    assert (env.storage(TINY_PLUS_REPO) / "refs" / "main").read_text() == repo.commit
    assert not list(env.storage(TINY_PLUS_REPO).glob("blobs/*.incomplete"))
    for key in ("tag_list", "thresholds", "model_config"):
        assert record["files"][key]["path"].startswith(str(env.hf_home))
    # strict layout: all 199 tensors of the tiny RAM++ checkpoint accounted for
    layout = record["verification"]["layout"]
    assert layout["tagging_tensors"] + layout["stored_buffers_matched"] == 199
    # the token went to the hub, never to the CDN (another origin); a progress bar was shown
    assert all(r.headers.get("authorization") == f"Bearer {TOKEN}" for r in env.hub.requests("hub"))
    cdn = env.hub.requests("cdn", "GET")
    assert len(cdn) == 1 and "authorization" not in cdn[0].headers and cdn[0].sent == len(data)
    assert "tiny_ram_plus.pth" in env.download_stderr and "100%" in env.download_stderr
    env.assert_loopback_only()


def test_second_download_and_offline_download_use_the_cache(downloaded):
    env = downloaded
    before = len(env.hub.requests("cdn"))
    again = env.tagmap("models", "download", "tiny_ram_plus_test")
    assert again.returncode == 0, again.stderr
    assert len(env.hub.requests("cdn")) == before  # nothing transferred
    hub_before = len(env.hub.requests("hub"))
    offline = env.tagmap("models", "download", "tiny_ram_plus_test", HF_HUB_OFFLINE="1")
    assert offline.returncode == 0, offline.stderr
    assert len(env.hub.requests("hub")) == hub_before  # offline: no request at all
    # huggingface_hub itself finds the file in its cache
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(TINY_PLUS_REPO, "tiny_ram_plus.pth", cache_dir=env.hf_home / "hub")
    assert found == env.record("tiny_ram_plus_test")["checkpoint"]["path"]
    env.assert_loopback_only()


def test_list_and_verify(downloaded):
    env = downloaded
    listed = env.tagmap("models", "list", "--json")
    assert listed.returncode == 0, listed.stderr
    rows = {r["name"]: r for r in json.loads(listed.stdout)["models"]}
    assert json.loads(listed.stdout)["models_folder"] == str(env.models)
    assert rows["tiny_ram_plus_test"]["status"] == "present"
    assert rows["ram_plus_swin_large_14m"]["status"] == "not downloaded"
    assert rows["ram_plus_swin_large_14m"]["source"] == (
        "https://huggingface.co/xinyu1205/recognize-anything-plus-model/blob/main/ram_plus_swin_large_14m.pth"
    )
    assert rows["ram_swin_large_14m"]["source"].startswith(
        "https://huggingface.co/spaces/xinyu1205/Recognize_Anything-Tag2Text/"
    )
    assert rows["efficientnet-lite0"]["status"] == "installed"
    text = env.tagmap("models", "list")
    assert (
        f"models folder: {env.models}" in text.stdout
        and "tagmap models download ram_plus_swin_large_14m" in text.stdout
    )
    verified = env.tagmap("models", "verify", "tiny_ram_plus_test")
    assert verified.returncode == 0, verified.stderr
    assert "ok: strict layout" in verified.stderr and "ok: hash equals the hub's" in verified.stderr
    env.assert_loopback_only()


def test_tag_by_name_reproduces_the_reference_tags_offline(downloaded, ram_reference, shared_data):
    env = downloaded
    ref = np.load(ram_reference / "tiny_ram_plus_io.npz")
    photo = shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg"
    result = env.tagmap(  # the reference is one pass over the full image: no crop ensemble
        "tag", "--tagger", "ram_plus", "--tagger-model", "tiny_ram_plus_test", "--no-crop-ensemble", str(photo),
        "--json", HF_HUB_OFFLINE="1",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    tags = [t["tag"] for t in json.loads(result.stdout)[0]["tags"]]
    assert " | ".join(tags) == str(ref["tags"][0])
    env.assert_loopback_only()


def test_missing_model_names_the_download_command(fresh, shared_data):
    photo = shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg"
    result = fresh.tagmap("tag", "--tagger", "ram_plus", str(photo))
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert (
        "model ram_plus_swin_large_14m is not downloaded: run `tagmap models download ram_plus_swin_large_14m`"
        in lines[0]
    )
    ram = fresh.tagmap("tag", "--tagger", "ram", str(photo))
    assert ram.returncode == 2 and "tagmap models download ram_swin_large_14m" in ram.stderr
    wrong = fresh.tagmap("tag", "--tagger", "ram", "--tagger-model", "tiny_ram_plus_test", str(photo))
    assert wrong.returncode == 2 and "use --tagger ram_plus" in wrong.stderr
    unknown = fresh.tagmap("models", "download", "no_such_model")
    assert (
        unknown.returncode == 2
        and "unknown model 'no_such_model'; known models: ram_plus_swin_large_14m" in unknown.stderr
    )
    fresh.assert_loopback_only()


def test_offline_without_the_file_is_one_line(fresh):
    result = fresh.tagmap("models", "download", "tiny_ram_plus_test", HF_HUB_OFFLINE="1")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "HF_HUB_OFFLINE is set" in result.stderr and "tagmap models add" in result.stderr
    assert fresh.hub.requests("hub") == []
    fresh.assert_loopback_only()


def _as_a_terminal_would():
    """In the child: Ctrl-C as a foreground process gets it (default action, not blocked), whatever
    the test runner's own process inherited."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


# slow: in the whole suite after the issue 18 merge, the download child once ignored the Ctrl-C for
# 60 s in a clean-clone CI run (alone, and in every other run, it passes in 5 s); the child now
# starts with the terminal's SIGINT disposition, and the test runs with `make test-all`
@pytest.mark.slow
def test_interrupted_download_resumes_where_it_stopped(fresh):
    data = fresh.plus_files["tiny_ram_plus.pth"]
    blob = sha256(data)
    fresh.hub.stall_after[blob] = 1_500_000  # the CDN sends 1.5 MB, then waits
    partial = fresh.storage(TINY_PLUS_REPO) / "blobs" / f"{blob}.incomplete"
    proc = subprocess.Popen(
        [TAGMAP, "models", "download", "tiny_ram_plus_test"],
        # the read timeout (10 s by default) must not end the stall before the Ctrl-C does: on a
        # loaded machine it once did, and huggingface_hub's retries then stalled again
        env=fresh.environ(HF_HUB_DOWNLOAD_TIMEOUT="120"),
        cwd=fresh.root,
        preexec_fn=_as_a_terminal_would,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (partial.exists() and partial.stat().st_size >= 1 << 20):
        assert proc.poll() is None and time.monotonic() < deadline, "the download did not start"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted" in err and "run the same command again to resume" in err and "Traceback" not in err
    kept = partial.stat().st_size
    assert kept == 1 << 20  # written in 1 MiB pieces: what arrived before the stall, whole pieces
    assert not (fresh.models / "tiny_ram_plus_test.json").exists()
    fresh.hub.stall_after.clear()
    fresh.hub.release.set()
    again = fresh.tagmap("models", "download", "tiny_ram_plus_test")
    assert again.returncode == 0, again.stderr
    last = fresh.hub.requests("cdn", "GET")[-1]
    assert last.headers["range"] == f"bytes={kept}-" and last.status == 206 and last.sent == len(data) - kept
    record = fresh.record("tiny_ram_plus_test")
    assert record["checkpoint"]["sha256"] == blob and record["source"]["resumed_from_bytes"] == kept
    assert not partial.exists()
    fresh.assert_loopback_only()


def test_lost_connection_is_resumed_within_the_run(fresh):
    data = fresh.plus_files["tiny_ram_plus.pth"]
    fresh.hub.drop_after[sha256(data)] = 2_500_000  # the connection breaks once, after 2.5 MB
    result = fresh.tagmap("models", "download", "tiny_ram_plus_test")
    assert result.returncode == 0, result.stderr
    gets = fresh.hub.requests("cdn", "GET")
    assert len(gets) == 2 and "range" not in gets[0].headers
    assert gets[1].headers["range"] == f"bytes={2 << 20}-" and gets[1].status == 206
    assert fresh.record("tiny_ram_plus_test")["checkpoint"]["sha256"] == sha256(data)
    fresh.assert_loopback_only()


def test_corrupted_download_is_rejected(fresh):
    repo = fresh.hub.repos[("model", TINY_PLUS_REPO)]
    repo.announced_sha256["tiny_ram_plus.pth"] = "ab" * 32  # the hub's hash is not the bytes' hash
    result = fresh.tagmap("models", "download", "tiny_ram_plus_test")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "is not the hub's" in result.stderr and "corrupted" in result.stderr
    assert not (fresh.models / "tiny_ram_plus_test.json").exists()
    blobs = {p.name for p in (fresh.storage(TINY_PLUS_REPO) / "blobs").iterdir()}
    assert not {"ab" * 32, f"{'ab' * 32}.incomplete", sha256(fresh.plus_files["tiny_ram_plus.pth"])} & blobs
    assert not any(name.endswith(".incomplete") for name in blobs)  # no partial, no checkpoint blob left
    fresh.assert_loopback_only()


HOSTILE_NAMES = ("../../../../../ESCAPED", "..%2F..%2FESCAPED", "/tmp/ESCAPED", "ab" * 19 + "/x")


@pytest.mark.parametrize(
    "header",
    ["checkpoint etag", "small file etag", "commit"],
)
def test_a_hub_answer_that_is_not_a_hub_hash_is_refused_and_writes_nothing(fresh, header):
    """Issue 20 #1: the hub's ETag and commit become cache paths; only 40/64-hex hashes may."""
    repo = fresh.hub.repos[("model", TINY_PLUS_REPO)]
    for hostile in HOSTILE_NAMES:
        repo.announced_sha256.clear(), repo.announced_etag.clear()
        repo.announced_commit = None
        if header == "checkpoint etag":
            repo.announced_sha256["tiny_ram_plus.pth"] = hostile
        elif header == "small file etag":
            for name in fresh.plus_files:
                if name not in repo.lfs:
                    repo.announced_etag[name] = hostile
        else:
            repo.announced_commit = hostile
        result = fresh.tagmap("models", "download", "tiny_ram_plus_test")
        assert result.returncode == 2, result.stderr
        assert "Traceback" not in result.stderr
        errors = [line for line in result.stderr.splitlines() if "error:" in line]
        assert len(errors) == 1 and "refused, nothing written" in errors[0], result.stderr
        assert result.stderr.rstrip().endswith(errors[0].strip())  # the refusal is the last line, alone
        assert "is not a hub hash" in errors[0] or "is not a commit hash" in errors[0]
        # nothing named by the server anywhere: not in the cache, not beside it, not in /tmp
        escaped = [p for p in fresh.root.rglob("*") if "ESCAPED" in p.name or p.name.endswith(".incomplete")]
        assert escaped == [] and not Path("/tmp/ESCAPED").exists()
        assert not (fresh.models / "tiny_ram_plus_test.json").exists()
        # the cache holds only files named by hub hashes (small files fetched before the refusal)
        cached = [p for p in (fresh.root / "hf").rglob("*") if p.is_file() and p.parent.name == "blobs"]
        assert all(re.fullmatch(r"[0-9a-f]{40}|[0-9a-f]{64}", p.name) for p in cached), cached
        assert sha256(fresh.plus_files["tiny_ram_plus.pth"]) not in {p.name for p in cached}
    fresh.assert_loopback_only()


def test_hub_metadata_check_accepts_hub_hashes_only():
    from tagmap.errors import InputError
    from tagmap.models.hub import check_hub_metadata

    check_hub_metadata({"etag": '"' + "a" * 40 + '"', "x-repo-commit": "b" * 40}, "u")
    check_hub_metadata({"x-linked-etag": 'W/"' + "C" * 64 + '"', "etag": "whatever"}, "u")
    for bad in ({"etag": "a" * 39}, {"etag": "g" * 40}, {"x-linked-etag": "a" * 63}, {"x-repo-commit": "a" * 64}):
        with pytest.raises(InputError):
            check_hub_metadata(bad, "u")


def test_wrong_layout_is_rejected(fresh, ram_reference, tmp_path):
    stored = torch.load(ram_reference / "tiny_ram_plus.pth", weights_only=True)["model"]
    stored = dict(stored)
    del stored["tagging_head.encoder.layer.1.output.dense.bias"]
    stored["fc.weight"] = torch.zeros(1, 33)
    path = tmp_path / "bad.pth"
    torch.save({"model": stored}, path)
    files = {**fresh.plus_files, "tiny_ram_plus.pth": path.read_bytes()}
    fresh.hub.add_repo("tagmap-test/bad-layout", files)
    fresh.add_spec(spec("bad_layout_test", "ram_plus", "tagmap-test/bad-layout", files, "tiny_ram_plus.pth"))
    result = fresh.tagmap("models", "download", "bad_layout_test")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "does not match the RAM++ architecture" in result.stderr
    assert "1 missing keys (e.g. tagging_head.encoder.layer.1.output.dense.bias)" in result.stderr
    assert "fc.weight (1, 33) vs model (1, 32)" in result.stderr
    assert not (fresh.models / "bad_layout_test.json").exists()
    fresh.assert_loopback_only()


def test_space_repository_and_a_pickled_checkpoint_converted_with_trust(fresh, ram_reference, tmp_path, shared_data):
    """RAM comes from a Space (as upstream's RAM does); its file needs full unpickling."""
    stored = torch.load(ram_reference / "tiny_ram.pth", weights_only=True)["model"]
    path = tmp_path / "pickled.pth"
    torch.save({"model": stored, "config": argparse.Namespace(lr=1e-4)}, path)
    files = {**repo_files(ram_reference, "tiny_ram"), "tiny_ram.pth": path.read_bytes()}
    fresh.hub.add_repo("tagmap-test/tiny-ram-space", files, repo_type="space")
    fresh.add_spec(spec("tiny_ram_test", "ram", "tagmap-test/tiny-ram-space", files, "tiny_ram.pth", repo_type="space"))
    refused = fresh.tagmap("models", "download", "tiny_ram_test")
    assert refused.returncode == 2 and "does not load with torch.load(weights_only=True)" in refused.stderr
    assert "--trust-checkpoint" in refused.stderr
    assert not (fresh.models / "tiny_ram_test.json").exists()
    assert fresh.hub.requests("hub")[0].path.startswith("/spaces/tagmap-test/tiny-ram-space/resolve/main/")
    trusted = fresh.tagmap("models", "download", "tiny_ram_test", "--trust-checkpoint")
    assert trusted.returncode == 0, trusted.stderr
    record = fresh.record("tiny_ram_test")
    converted = Path(record["weights_only_file"]["path"])
    assert converted == fresh.models / "tiny_ram_test.weights_only.pth"
    assert record["weights_only_file"]["converted_from_sha256"] == sha256(path.read_bytes())
    assert record["weights_only_file"]["captioning_tensors_dropped"] > 0
    assert len(fresh.hub.requests("cdn", "GET")) == 1  # the second run found the file in the cache
    # verify reuses the converted file (no second unpickling needed, no flag)
    assert fresh.tagmap("models", "verify", "tiny_ram_test").returncode == 0
    ref = np.load(ram_reference / "tiny_ram_io.npz")
    photo = shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg"
    tagged = fresh.tagmap(
        "tag", "--tagger", "ram", "--tagger-model", "tiny_ram_test", "--no-crop-ensemble", str(photo), "--json"
    )
    assert tagged.returncode == 0, tagged.stderr
    assert " | ".join(t["tag"] for t in json.loads(tagged.stdout)[0]["tags"]) == str(ref["tags"][0])
    fresh.assert_loopback_only()


def test_verify_and_the_tagger_catch_a_file_truncated_after_download(fresh, shared_data):
    assert fresh.tagmap("models", "download", "tiny_ram_plus_test").returncode == 0
    record = fresh.record("tiny_ram_plus_test")
    blob = Path(record["checkpoint"]["path"]).resolve()
    size = blob.stat().st_size
    with open(blob, "r+b") as handle:
        handle.truncate(size - 40_000)
    photo = shared_data / "7scenes_redkitchen_tsdf_subset" / "frames" / "frame-000000.color.jpg"
    tagged = fresh.tagmap("tag", "--tagger", "ram_plus", "--tagger-model", "tiny_ram_plus_test", str(photo))
    assert tagged.returncode == 2 and "changed since it was verified" in tagged.stderr
    verified = fresh.tagmap("models", "verify", "tiny_ram_plus_test")
    assert verified.returncode == 2 and "Traceback" not in verified.stderr
    assert (
        f"truncated download: {(size - 40_000) / 1e6:.2f} of {size / 1e6:.2f} MB (upstream RAM issue #105)"
        in verified.stderr
    )
    assert fresh.record("tiny_ram_plus_test")["verification"]["ok"] is False
    tagged = fresh.tagmap("tag", "--tagger", "ram_plus", "--tagger-model", "tiny_ram_plus_test", str(photo))
    assert tagged.returncode == 2 and "failed verification (" in tagged.stderr
    fresh.assert_loopback_only()


def test_pipeline_builds_a_map_with_tagger_ram_plus_by_name(downloaded, ram_reference, sevenscenes, tmp_path):
    env = downloaded
    scene = sevenscenes_subset(sevenscenes, tmp_path / "kitchen", every=10, count=4)
    out = tmp_path / "out"
    result = run_luigi(
        [
            "BuildTagMap",
            "--scene-dir",
            str(scene),
            "--out-dir",
            str(out),
            "--tagger",
            "ram_plus",
            "--tagger-model",
            "tiny_ram_plus_test",
            "--crop-ensemble",
            "false",
            "--local-scheduler",
        ],
        env=env.environ(HF_HUB_OFFLINE="1"),
    )
    assert result.returncode == 0, result.stderr[-3000:]
    import pyarrow.parquet as pq

    from tagmap.mapdir.artifacts import read_manifest

    tags = pq.read_table(out / "tags.parquet").to_pandas()
    ref = np.load(ram_reference / "tiny_ram_plus_io.npz")
    frame0 = tags[tags["viewpoint_id"] == "frame-000000"]
    assert sorted(frame0["tag"]) == sorted(str(ref["tags"][0]).split(" | "))
    expected = dict(zip(ref["tag_list"], ref["probs"][0]))
    assert all(abs(c - expected[t]) < 1e-5 for t, c in zip(frame0["tag"], frame0["confidence"]))
    assert set(tags["viewpoint_id"]) > {"frame-000000"}  # the other frames were tagged too
    manifest = read_manifest(out / "manifest.json")
    model = manifest["tagger"]["model"]
    record = env.record("tiny_ram_plus_test")
    assert model["name"] == "tiny_ram_plus_test" and model["sha256"] == record["checkpoint"]["sha256"]
    assert model["source"]["repo_id"] == TINY_PLUS_REPO and model["source"]["commit"] == record["source"]["commit"]
    assert manifest["parameters"]["tagging"]["tagger_model"] == "tiny_ram_plus_test"
    env.assert_loopback_only()


def test_pipeline_without_the_model_names_the_download_command(fresh, sevenscenes, tmp_path):
    scene = sevenscenes_subset(sevenscenes, tmp_path / "kitchen", every=10, count=2)
    result = run_luigi(
        [
            "BuildTagMap",
            "--scene-dir",
            str(scene),
            "--out-dir",
            str(tmp_path / "out"),
            "--tagger",
            "ram_plus",
            "--local-scheduler",
        ],
        env=fresh.environ(),
    )
    assert result.returncode != 0
    assert "run `tagmap models download ram_plus_swin_large_14m`" in result.stdout + result.stderr
    fresh.assert_loopback_only()


# ------------------------------------------------------------------------------- add (no network)


@pytest.fixture
def models_folder(tmp_path, monkeypatch):
    folder = tmp_path / "models"
    monkeypatch.setenv("TAGMAP_MODELS", str(folder))
    return folder


def test_add_names_the_common_failures_in_one_line(models_folder, ram_reference, tmp_path):
    from tagmap.models import add

    name = "ram_plus_swin_large_14m"
    pointer = tmp_path / "ram_plus_swin_large_14m.pth"
    pointer.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:" + "0" * 64 + "\nsize 3011377321\n")
    with pytest.raises(InputError) as info:
        add(name, pointer)
    message = str(info.value)
    assert "\n" not in message and "is a git-lfs pointer file" in message and "of a 3.01 GB file" in message
    assert "invalid load key, 'v'" in message and "#17" in message and "tagmap models download" in message
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes((ram_reference / "tiny_ram_plus.pth").read_bytes()[:-20_000])
    with pytest.raises(InputError, match=r"truncated download: a zip archive without its end record .*#105"):
        add(name, truncated)
    # a RAM++ file registered as RAM and the reverse (upstream issue #129)
    with pytest.raises(InputError, match=r"this is a RAM\+\+ checkpoint: use --tagger ram_plus"):
        add("ram_swin_large_14m", ram_reference / "tiny_ram_plus.pth")
    with pytest.raises(InputError, match=r"this is a RAM checkpoint: use --tagger ram"):
        add(name, ram_reference / "tiny_ram.pth")
    # the built-in model is checked against the full-size layout: the tiny file does not pass
    with pytest.raises(
        InputError,
        match=r"does not match the RAM\+\+ architecture being built \(384 px.*"
        r"label_embed \(816, 512\) vs model \(233835, 512\)",
    ):
        add(name, ram_reference / "tiny_ram_plus.pth")
    assert not list(models_folder.glob("*.json")) if models_folder.exists() else True


def test_cli_add_bad_file_is_one_line_exit_2(tmp_path, ram_reference):
    pointer = tmp_path / "ram_swin_large_14m.pth"
    pointer.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:" + "1" * 64 + "\nsize 5630000000\n")
    env = {**os.environ, "TAGMAP_MODELS": str(tmp_path / "models")}
    result = subprocess.run(
        [TAGMAP, "models", "add", "ram_swin_large_14m", str(pointer)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("tagmap models: error: ")
    assert "git-lfs pointer" in result.stderr


# ------------------------------------------------------------------------------- exact layout


def _meta_state_dict(tsv: Path) -> dict[str, torch.Tensor]:
    import csv

    out = {}
    with tsv.open() as handle:
        for row in csv.DictReader(handle, delimiter="\t"):
            shape = () if row["shape"] == "scalar" else tuple(int(x) for x in row["shape"].split("x"))
            out[row["key"]] = torch.empty(shape, dtype=getattr(torch, row["dtype"]), device="meta")
    return out


@pytest.mark.parametrize(
    "name,tsv",
    [
        ("ram_plus_swin_large_14m", "full_size_state_dict_ram_plus_swin_l_384.tsv"),
        ("ram_swin_large_14m", "full_size_state_dict_ram_swin_l_384.tsv"),
    ],
)
def test_builtin_layout_check_is_exact_for_the_full_size_models(ram_reference, name, tsv):
    from tagmap.models import get_spec
    from tagmap.models.registry import check_layout, small_files

    spec = get_spec(name)
    files = small_files(spec, fetch=False)
    full = _meta_state_dict(ram_reference / tsv)
    # meta tensors cannot be compared by value: leave the stored buffers out (the tiny tests compare them)
    full = {k: v for k, v in full.items() if not k.endswith((".relative_position_index", ".attn_mask"))}
    layout = check_layout(spec, full, files, tsv)
    assert layout["num_tags"] == 4585 and layout["image_size"] == 384
    assert layout["tagging_tensors"] == (367 if "plus" in name else 366)
    assert layout["captioning_tensors_ignored"] == (0 if "plus" in name else 641)
    for broken, what in (
        ({k: v for k, v in full.items() if k != "visual_encoder.layers.2.blocks.17.mlp.fc2.bias"}, "1 missing keys"),
        ({**full, "visual_encoder.extra.weight": torch.empty(3, device="meta")}, "1 unexpected keys"),
        (
            {**full, "image_proj.weight": torch.empty(512, 1024, device="meta")},
            "image_proj.weight (512, 1024) vs model (512, 1536)",
        ),
    ):
        with pytest.raises(
            InputError,
            match=r"does not match the RAM\+* architecture .*" + what.replace("(", r"\(").replace(")", r"\)"),
        ):
            check_layout(spec, broken, files, tsv)
    tiny = torch.load(ram_reference / ("tiny_ram_plus.pth" if "plus" in name else "tiny_ram.pth"), weights_only=True)[
        "model"
    ]
    with pytest.raises(InputError):
        check_layout(spec, tiny, files, "tiny")


def test_the_network_guard_records_what_goes_beyond_loopback(fresh):
    """The guard the other tests rely on is not vacuous: a lookup or connection elsewhere is refused and logged."""
    code = (
        "import socket\n"
        "for target in (('192.0.2.1', 80), ('huggingface.co', 443)):\n"
        "    try: socket.create_connection(target, timeout=0.5)\n"
        "    except OSError as e: print(type(e).__name__)\n"
        f"socket.create_connection(('127.0.0.1', {fresh.hub.hub.server_address[1]}), timeout=2).close()\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], env=fresh.environ(), capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    logged = fresh.netlog.read_text()
    assert "192.0.2.1" in logged and "huggingface.co" in logged and "127.0.0.1" not in logged
