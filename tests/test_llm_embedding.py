"""all-MiniLM-L6-v2 in numpy equals sentence-transformers; the resolver snaps by meaning above its
threshold; embedding caches are keyed by model and tag list and fall back to XDG folders."""

from __future__ import annotations

import numpy as np
import pytest
from llm_helpers import no_network  # noqa: F401

from tagmap.grounding import paths
from tagmap.grounding.embedding import MiniLM, default_model_dir
from tagmap.grounding.resolver import SNAP_THRESHOLD, TagResolver, tag_list_hash

pytestmark = pytest.mark.usefixtures("no_network")

TEXTS = [
    "fridge",
    "refrigerator",
    "Please heat up my lunch",
    "coffee table",
    "",
    "x" * 2000,
    "Can you go downstairs to meet the pizza delivery driver?",
    "tv",
    "ÜBER café 東京",
    "barbecue grill",
]


@pytest.fixture(scope="module")
def model():
    return MiniLM()


def test_numpy_minilm_equals_sentence_transformers(model):
    from sentence_transformers import SentenceTransformer

    ref = SentenceTransformer(str(default_model_dir()), device="cpu").encode(TEXTS, batch_size=4)
    ours = model.encode(TEXTS, batch_size=3)  # other batches: padding must not change a row
    assert ours.shape == (len(TEXTS), 384) and ours.dtype == np.float32
    assert np.abs(ours - ref).max() < 1e-5
    assert np.allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-5)


def test_resolver_exact_meaning_or_nearest(model):
    r = TagResolver(["couch", "fridge", "toilet bowl", "side table", "kitchen"], model=model)
    assert r.resolve("  Side_Table ").used == "side table" and r.resolve("Fridge").method == "exact"
    sofa = r.resolve("sofa")
    assert sofa.used == "couch" and sofa.method == "meaning" and sofa.score >= SNAP_THRESHOLD
    assert r.resolve("refrigerator").used == "fridge" and r.resolve("toilet").used == "toilet bowl"
    table = r.resolve("table")  # related, not the same thing: not snapped (cosine 0.77)
    assert not table.found and table.nearest_tags()[0] == "side table" and table.score < SNAP_THRESHOLD
    printer = r.resolve("printer")
    assert not printer.found and len(printer.nearest) == 5
    scores = [s for _, s in printer.nearest]
    assert scores == sorted(scores, reverse=True)
    assert not r.resolve("   ").found


def test_tag_embeddings_are_cached_by_model_and_tag_list(tmp_path, model):
    tags = ["couch", "fridge", "mug"]
    r = TagResolver(tags, cache_dir=tmp_path, model=model)
    e = r.embeddings
    path = r.cache_path()
    assert path.exists() and tag_list_hash(tags) in path.name and model.model_id in path.name
    # shipped (int8) rows: within a quantisation step of the model's own embeddings
    assert (np.sum(e * model.encode(tags), axis=1) > 0.999).all()
    # the cache is what a second resolver reads (order of the tags does not matter)
    np.save(path, np.load(path) * 0 + 1)  # marked, still the right shape
    again = TagResolver(["mug", "couch", "fridge"], cache_dir=tmp_path, model=model)
    assert np.all(again.embeddings == 1)
    # another tag list: another file
    other = TagResolver(tags + ["sink"], cache_dir=tmp_path, model=model)
    assert other.cache_path() != path and other.embeddings.shape == (4, 384)
    # a broken cache is recomputed
    path.write_bytes(b"junk")
    assert np.allclose(TagResolver(tags, cache_dir=tmp_path, model=model).embeddings, e, atol=1e-6)


def test_the_shipped_embeddings_are_the_models_and_only_for_that_model(tmp_path, model):
    """data/tag_knowledge_emb.npz holds every known tag name and knowledge text, int8: within a
    quantisation step of the model; texts it lacks are embedded; another model's file is ignored."""
    from tagmap.grounding.embedding import Shipped, quantise, text_keys
    from tagmap.grounding.knowledge import Knowledge

    texts = ["couch", "3D CG rendering", *Knowledge().entry("fridge").texts]
    shipped = Shipped(model.model_id)
    emb, found = shipped.lookup(texts + ["zzqx not a tag"])
    assert found.tolist() == [True] * len(texts) + [False]
    assert (np.sum(emb[: len(texts)] * model.encode(texts), axis=1) > 0.999).all()
    both = model.encode_known(["couch", "zzqx not a tag"])
    assert np.allclose(both[1], model.encode(["zzqx not a tag"])[0], atol=1e-6)
    codes, scale = quantise(model.encode(["couch"]))
    other = tmp_path / "other.npz"
    np.savez(other, keys=text_keys(["couch"]), codes=codes, scale=scale, model_id=np.array("another-model"))
    assert not Shipped(model.model_id, other).lookup(["couch"])[1].any()
    assert not Shipped(model.model_id, tmp_path / "missing.npz").lookup(["couch"])[1].any()


def test_the_shipped_embeddings_are_up_to_date(model):
    """Every text data/make_knowledge_embeddings.py embeds is in the shipped file (regenerate it
    after changing the knowledge table or the overlay)."""
    import importlib.util

    from tagmap.grounding.embedding import Shipped
    from tagmap.resources import data_dir

    spec = importlib.util.spec_from_file_location("mke", data_dir() / "make_knowledge_embeddings.py")
    mke = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mke)
    texts = mke.texts()
    found = Shipped(model.model_id).lookup(texts)[1]
    assert found.all(), [t for t, ok in zip(texts, found) if not ok][:10]


def test_read_only_maps_use_the_xdg_folders(tmp_path, monkeypatch):
    mapd = tmp_path / "map"
    mapd.mkdir()
    assert paths.cache_dir(mapd) == mapd / "cache" and paths.transcripts_dir(mapd) == mapd / "transcripts"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xc"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "xs"))
    real = paths._writable
    monkeypatch.setattr(paths, "_writable", lambda d: False if mapd in d.parents or d == mapd else real(d))
    c, t = paths.cache_dir(mapd), paths.transcripts_dir(mapd)
    assert c.parent == tmp_path / "xc" / "tagmap" / "maps" and c.name.startswith("map-")
    assert t.parent == tmp_path / "xs" / "tagmap" / "transcripts" and t.name == c.name


def test_exact_lookups_write_nothing_into_the_map(tmp_path):
    from test_tools import viewpoints

    from tagmap.mapdir import artifacts
    from tagmap.tag_map import TagMap
    from tagmap.tools import TagMapTools
    from tagmap.viewpoints import look_at

    tm = TagMap.from_dict(viewpoints([look_at([0, 0, 0], [1, 0, 0])]), {"mug": ["v0"]})
    artifacts.save_map(tmp_path, tm)
    tools = TagMapTools.open(tmp_path)
    assert tools.localize_tag("MUG")["found"] and not (tmp_path / "cache").exists()
    tools.localize_tag("cup")  # by meaning: the embeddings are cached beside the map
    assert len(list((tmp_path / "cache").glob("tag_embeddings-*.npy"))) == 1
