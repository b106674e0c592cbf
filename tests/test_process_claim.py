"""Claim files shared by processes on one machine (fsaavn_jax/process_claim.py)."""

from __future__ import annotations

import os
import subprocess
import time

from fsaavn_jax import process_claim


def test_one_live_holder_and_dead_or_abandoned_claims_taken_over(tmp_path):
    path = str(tmp_path / "sub" / "work.claim")
    mine = process_claim.claim(path)
    assert mine == path and process_claim.holder(path) == os.getpid()
    assert process_claim.claim(path) is None  # held by a live process (this one)
    process_claim.release(path)
    process_claim.release(path)  # already gone is fine
    assert not os.path.exists(path)

    dead = subprocess.Popen(["true"])
    dead.wait()
    with open(path, "w") as fh:
        fh.write(str(dead.pid))
    assert process_claim.claim(path) == path and process_claim.holder(path) == os.getpid()
    os.unlink(path)

    # An empty claim: being written by its maker while fresh, abandoned (a crash) once old.
    open(path, "w").close()
    assert process_claim.holder(path) == 0 and process_claim.claim(path) is None
    old = time.time() - 60
    os.utime(path, (old, old))
    assert process_claim.claim(path) == path and process_claim.holder(path) == os.getpid()
