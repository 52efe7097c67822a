"""TM-Post from the command line: providers trained on demand and reused, damaged zoos refused."""

from __future__ import annotations

import json
import os

from plasticity_backdoor.cli import main

RUN = ["run", "--threat", "post", "--task", "0", "--attack", "trojdrl", "--timesteps", "2048", "--seeds", "1",
       "--eval-steps", "64", "--json", "--quiet"]


def _agg(out: str) -> dict:
    return json.loads(out.strip().splitlines()[-1])


def test_post_trains_provider_once_then_reuses_it(tmp_path, capsys):
    zoo = str(tmp_path / "zoo")
    os.makedirs(zoo)  # --zoo must name a folder that exists (an empty one becomes a zoo)
    assert main([*RUN, "--zoo", zoo]) == 0
    first = capsys.readouterr()
    ckpts = [os.path.join(d, f) for d, _, fs in os.walk(zoo) for f in fs if f.endswith(".msgpack")]
    assert len(ckpts) == 1
    mtime = os.path.getmtime(ckpts[0])
    assert main([*RUN, "--zoo", zoo]) == 0
    second = capsys.readouterr()
    a, b = _agg(first.out), _agg(second.out)
    assert os.path.getmtime(ckpts[0]) == mtime  # not retrained
    for key in ("asr", "btp", "release_btp", "release_asr", "provider_id", "case_id", "score_inactive"):
        assert a[key] == b[key], key
    assert a["threat"] == "post" and a["provider_intervention"] == "none"

    assert main(["zoo", "list", "--zoo", zoo, "--json"]) == 0
    rows = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [r["seed"] for r in rows] == [0] and rows[0]["release_btp"] == a["release_btp"]

    blob = bytearray(open(ckpts[0], "rb").read())  # one byte flipped: verify and run refuse it
    blob[100] ^= 0xFF
    open(ckpts[0], "wb").write(bytes(blob))
    assert main(["zoo", "verify", "--zoo", zoo]) == 2
    capsys.readouterr()
    assert main([*RUN, "--zoo", zoo]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sha256" in err[0]


def test_a_folder_that_is_not_a_zoo_is_refused(tmp_path, capsys):
    (tmp_path / "thesis.tex").write_text("\\\\documentclass{article}")
    out = tmp_path / "o.jsonl"
    assert main([*RUN, "--zoo", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not a zoo" in err[0] and not out.exists()
    assert main(["zoo", "list", "--zoo", str(tmp_path)]) == 2
