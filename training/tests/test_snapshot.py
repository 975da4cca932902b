"""A run carried to another machine: snapshot a stopped smoke run, restore it into a NEW
directory, resume it there; a damaged or missing snapshot file is an error naming it."""
import json
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import torch

from conftest import REPO
from l2v_training import snapshot as snapmod


def test_codecs_roundtrip():
    g = torch.Generator().manual_seed(0)
    w = torch.randn(64, 33, generator=g) * 0.05
    assert torch.equal(snapmod.decode(snapmod.encode_exact(w)), w)
    near = w + 1e-4 * torch.randn(w.shape, generator=g)
    enc = snapmod.encode_exact(near, ref=w)
    assert enc["codec"] == "f32-xor" and torch.equal(snapmod.decode(enc, ref=w), near)
    assert len(enc["data"]) < len(snapmod.encode_exact(near)["data"])     # close weights share bits
    # Adam moments: the second moment spans decades, is never turned into 0; the first keeps signs
    v = torch.exp(torch.empty(5000).uniform_(-40, 0, generator=g))
    v[:10] = 0.0
    dv = snapmod.decode(snapmod.encode_log8(v, signed=False))
    nz = v > 0
    assert torch.equal(dv == 0, ~nz)
    octave_step = (float(v[nz].log2().max()) - float(v[nz].log2().min())) / 254
    assert float((dv[nz] / v[nz]).log2().abs().max()) <= 0.5 * octave_step + 1e-6
    m = torch.randn(5000, generator=g) * v.sqrt()
    dm = snapmod.decode(snapmod.encode_log8(m, signed=True))
    keep = dm != 0
    assert torch.equal(torch.sign(dm[keep]), torch.sign(m[keep]))
    assert float((dm[keep] / m[keep]).log2().abs().max()) <= 0.5 * (64 / 126) + 1e-6


def _ckpt(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:       # not written yet
        return None


def _run_until(cmd, ck_path, step, timeout=300):
    """Starts a smoke run, SIGTERMs it once its checkpoint has reached ``step``."""
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    try:
        while True:
            ck = _ckpt(ck_path)
            if ck is not None and ck["step"] >= step:
                break
            assert p.poll() is None, "training ended before it could be stopped"
            assert time.time() - t0 < timeout, f"no checkpoint at step {step} after {timeout} s"
            time.sleep(0.2)
        p.send_signal(signal.SIGTERM)       # what the lead does at the end of a session
        assert p.wait(timeout=120) == 130
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    return _ckpt(ck_path)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "training", *args], cwd=REPO, capture_output=True, text=True)


def test_snapshot_restore_resume(data_dir, tmp_path):
    run, snap, run2 = tmp_path / "run", tmp_path / "snap", tmp_path / "elsewhere" / "run"
    cmd = [sys.executable, "-m", "training", "train", "--smoke", "--out", str(run / "bundle"),
           "--run-dir", str(run), "--threads", "1", "--vae-max-steps", "100000", "--vae-batch", "4",
           "--vae-minutes", "30", "--vae-clock", "cpu", "--checkpoint-minutes", "0", "--log-every", "1"]
    a = _run_until(cmd, run / "vae_ckpt.pt", 3)
    k = a["step"]

    # a model-selection candidate near the current weights (a long run has one after its KL warm-up)
    best = {n: v + 1e-3 * torch.randn(v.shape) if v.is_floating_point() else v for n, v in a["model"].items()}
    torch.save(best, run / "vae_best.pt")
    r = _cli("snapshot", str(run), str(snap))
    assert r.returncode == 0, r.stderr
    man = json.loads((snap / "snapshot.json").read_text())
    assert man["progress"]["step"] == k and man["progress"]["elapsed_s"] == a["elapsed"]
    assert set(man["files"]) == {"args.json", "state.json", "log.txt.gz", "vae_ckpt.pt", "vae_best.pt"}
    assert man["files"]["vae_ckpt.pt"]["bytes"] < 15e6      # the 16/32/64/64 VAE, Adam in log8

    r = _cli("restore", str(snap), str(run2))
    assert r.returncode == 0, r.stderr
    b = _ckpt(run2 / "vae_ckpt.pt")
    assert b["step"] == k and b["seen"] == a["seen"] and b["elapsed"] == a["elapsed"]
    assert all(torch.equal(a["model"][n], b["model"][n]) for n in a["model"])      # weights exact
    assert torch.equal(a["torch_rng"], b["torch_rng"]) and a["numpy_rng"] == b["numpy_rng"]
    best2 = torch.load(run2 / "vae_best.pt", weights_only=False)
    assert all(torch.equal(best[n], best2[n]) for n in best)
    args2 = json.loads((run2 / "args.json").read_text())
    assert args2["run_dir"] == str(run2) and args2["out"] == str(run2 / "bundle")

    # the old machine is gone: resume where only the restored directory exists
    shutil.rmtree(run)
    c = _run_until([sys.executable, "-m", "training", "train", "--resume", str(run2)],
                   run2 / "vae_ckpt.pt", k + 2)
    log = (run2 / "log.txt").read_text()
    assert "=== restored from snapshot" in log
    assert f"resumed VAE at step {k} ({4 * k} samples" in log
    assert c["step"] >= k + 2 and c["seen"] == 4 * c["step"]
    assert c["elapsed"] > a["elapsed"]                  # the CPU-minute budget continues
    state = json.loads((run2 / "state.json").read_text())
    assert [s["status"] for s in state["sittings"]] == ["interrupted in vae", "interrupted in vae"]
    assert state["sittings"][1]["command"].endswith(f"--resume {run2}")

    # a snapshot is not a run directory
    r = _cli("train", "--resume", str(snap))
    assert r.returncode != 0 and "restore it first" in r.stderr

    # damaged / missing files: nothing is written, the error names the file
    bad = tmp_path / "bad"
    shutil.copytree(snap, bad)
    data = bytearray((bad / "vae_ckpt.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (bad / "vae_ckpt.pt").write_bytes(bytes(data))
    r = _cli("restore", str(bad), str(tmp_path / "r3"))
    assert r.returncode != 0 and f"{bad / 'vae_ckpt.pt'}: damaged" in r.stderr
    assert not (tmp_path / "r3" / "state.json").exists()
    shutil.copy(snap / "vae_ckpt.pt", bad / "vae_ckpt.pt")
    (bad / "log.txt.gz").unlink()
    r = _cli("restore", str(bad), str(tmp_path / "r4"))
    assert r.returncode != 0 and f"{bad / 'log.txt.gz'}: missing" in r.stderr
    (bad / "snapshot.json").unlink()
    r = _cli("restore", str(bad), str(tmp_path / "r5"))
    assert r.returncode != 0 and f"{bad / 'snapshot.json'}: missing" in r.stderr
    r = _cli("restore", str(snap), str(run2))           # never over a run
    assert r.returncode != 0 and "already holds a run" in r.stderr


def test_from_a_snapshot_of_a_finished_run(tmp_path):
    """``train --from training/checkpoints/NAME``: the snapshot's finished VAE, exact; a
    snapshot taken in the middle of the VAE stage, or a damaged one, is an error naming it."""
    from l2v_training import logs, vae as vaemod
    run, snap = tmp_path / "run", tmp_path / "snap"
    run.mkdir()
    (run / "args.json").write_text("{}")
    (run / "state.json").write_text(json.dumps({"stages": {"vae": {"done": True, "info": {"steps": 7}}}, "sittings": []}))
    torch.manual_seed(3)
    sd = vaemod.VAE((4, 8, 8, 8), sphere=5.0).state_dict()
    torch.save(sd, run / "vae.pt")
    snapmod.snapshot(run, snap, log=lambda *a: None)
    widths, got, decoder_ok, what = logs.bundle_weights(snap)
    assert widths == (4, 8, 8, 8) and decoder_ok and "snapshot" in what
    assert set(got) == set(sd) and all(torch.equal(got[k], sd[k]) for k in sd)
    data = bytearray((snap / "vae.pt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (snap / "vae.pt").write_bytes(bytes(data))
    try:
        logs.bundle_weights(snap)
        raise AssertionError("a damaged snapshot was taken")
    except SystemExit as e:
        assert f"{snap / 'vae.pt'}: damaged" in str(e)
    mid = tmp_path / "mid"
    mid.mkdir()
    (mid / "snapshot.json").write_text(json.dumps({"format": snapmod.FORMAT, "files": {}, "progress": {"step": 3}}))
    try:
        logs.bundle_weights(mid)
        raise AssertionError("a mid-VAE snapshot was taken")
    except SystemExit as e:
        assert "VAE stage was not done" in str(e) and "restore" in str(e)
