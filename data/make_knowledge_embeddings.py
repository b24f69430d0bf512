"""Writes data/tag_knowledge_emb.npz: the all-MiniLM-L6-v2 embeddings of every text the offline
baseline compares a request with, computed once here so that no map's first request has to.

Run from the repository root after changing data/tag_knowledge.tsv or data/llm_tag_uses.tsv:

    .venv/bin/python data/make_knowledge_embeddings.py

Texts: every name of the knowledge table and of the overlay, and RAM's tags as RAM spells them
(the tag names a map holds, what ``TagResolver`` embeds), and every knowledge text of each
(``Knowledge.entry(name).texts``: the WordNet line, its uses, the overlay's lines and clauses),
in the exact spelling the run time builds them. Stored quantised: per text an int8 vector and
its float32 scale (the largest component / 127; a cosine moves by less than 0.001), keyed by
the first 8 bytes of the text's BLAKE2b hash (little endian, sorted), with the model's id
(``MiniLM.model_id``): a different model ignores the file. Texts not in the file (a user's
overlay lines, a tag no table knows) are embedded at run time, as before, and cached in the
map's cache folder.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def texts() -> list[str]:
    from tagmap.grounding.knowledge import Knowledge

    k = Knowledge()
    names = list(k.table) + [n for n in k.overlay if n not in k.table]
    # RAM's tags as RAM spells them ("3D CG rendering"): the names a RAM map holds
    names += (REPO / "data" / "ram" / "ram_tag_list.txt").read_text(encoding="utf-8").splitlines()
    out: dict[str, None] = {}
    for n in names:
        if n.strip():
            out[n] = None
            for t in k.entry(n).texts:
                out[t] = None
    return list(out)


def main(target: str = str(REPO / "data" / "tag_knowledge_emb.npz")) -> None:
    from tagmap.grounding.embedding import MiniLM, quantise, text_keys

    model = MiniLM()
    all_texts = texts()
    emb = model.encode(all_texts)
    codes, scale = quantise(emb)
    keys = text_keys(all_texts)
    order = np.argsort(keys, kind="stable")
    if len(np.unique(keys)) != len(keys):
        raise SystemExit("two texts share a hash key; widen the key")
    np.savez(
        target,
        keys=keys[order],
        codes=codes[order],
        scale=scale[order],
        model_id=np.array(model.model_id),
    )
    size = Path(target).stat().st_size / 1e6
    print(f"{target}: {len(all_texts)} texts, {size:.1f} MB ({model.model_id})")


if __name__ == "__main__":
    main(*sys.argv[1:])
