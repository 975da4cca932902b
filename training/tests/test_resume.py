"""A training run killed in the middle of the VAE stage resumes from its last checkpoint."""
import json
import subprocess
import sys
import time

import torch

from conftest import REPO
from test_bundle import check_bundle

STEPS = 400


def _ckpt_step(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)["step"]
    except Exception:       # not written yet
        return -1


def test_kill_and_resume(data_dir, tmp_path):
    run, out = tmp_path / "run", tmp_path / "bundle"
    # tiny batches and a checkpoint after every step, so the kill lands mid-stage; the step
    # limit, not the time budget, ends the stage (however loaded the machine is)
    cmd = [sys.executable, "-m", "training", "train", "--smoke", "--out", str(out), "--run-dir", str(run),
           "--threads", "1", "--vae-max-steps", str(STEPS), "--vae-batch", "4", "--vae-minutes", "30",
           "--checkpoint-minutes", "0", "--log-every", "50"]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = run / "vae_ckpt.pt"
    t0 = time.time()
    try:
        while _ckpt_step(ck) < 3:
            assert p.poll() is None, "training ended before it could be interrupted"
            assert time.time() - t0 < 300, "no checkpoint after 300 s"
            time.sleep(0.2)
    finally:
        p.kill()            # SIGKILL: nothing gets written on the way out
        p.wait()
    k = _ckpt_step(ck)      # the checkpoint left behind is complete (atomic rename)
    assert 3 <= k < STEPS
    state = json.loads((run / "state.json").read_text())
    assert len(state["sittings"]) == 1 and "vae" not in state["stages"]
    assert state["sittings"][0]["seconds"] > 0       # counted up to its last checkpoint

    # an option given with --resume overrides the run's own (fewer checkpoints: faster)
    subprocess.run([sys.executable, "-m", "training", "train", "--resume", str(run),
                    "--checkpoint-minutes", "5"], cwd=REPO, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert json.loads((run / "args.json").read_text())["checkpoint_minutes"] == 5   # override kept
    log = (run / "log.txt").read_text()
    assert f"resumed VAE at step {k} ({4 * k} samples" in log
    man = check_bundle(out)
    tr = man["training"]
    assert tr["epochs"]["vae_steps"] == STEPS and tr["vae"]["samples"] == 4 * STEPS
    assert len(tr["sittings"]) == 2 and tr["sittings"][1]["command"].endswith(f"--resume {run} --checkpoint-minutes 5")
    assert tr["sittings"][1]["status"] == "done"
    # the total counts both sittings; the VAE's time continues from the checkpoint
    assert tr["seconds"]["total"] > tr["seconds"]["this_sitting"]
    assert tr["seconds"]["total"] >= tr["seconds"]["this_sitting"] + state["sittings"][0]["seconds"] - 1e-6
    assert tr["seconds"]["vae"] >= torch.load(ck, weights_only=False)["elapsed"] - 1e-6
    assert tr["command"] == "python3 -m training " + " ".join(cmd[3:])


def _ckpt(path):
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception:       # not written yet
        return None


def test_cpu_clock_does_not_spend_the_budget_while_stopped(data_dir, tmp_path):
    """--vae-clock cpu: the VAE budget (and its LR / KL schedule) counts the process's CPU
    time, so a run stopped with SIGSTOP (around timing benchmarks) spends none of it."""
    import signal
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "training", "train", "--smoke", "--out", str(tmp_path / "bundle"),
           "--run-dir", str(run), "--threads", "1", "--vae-max-steps", "100000", "--vae-batch", "4",
           "--vae-minutes", "30", "--vae-clock", "cpu", "--checkpoint-minutes", "0", "--log-every", "50"]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck_path = run / "vae_ckpt.pt"
    stop_s = 6.0

    def wait_step(k):
        t0 = time.time()
        while True:
            ck = _ckpt(ck_path)
            if ck is not None and ck["step"] >= k:
                return ck
            assert p.poll() is None, "training ended early"
            assert time.time() - t0 < 300, f"no checkpoint at step {k} after 300 s"
            time.sleep(0.2)
    try:
        wait_step(3)
        p.send_signal(signal.SIGSTOP)
        a = _ckpt(ck_path)              # the last checkpoint before the stop
        time.sleep(stop_s)
        p.send_signal(signal.SIGCONT)
        b = wait_step(a["step"] + 3)
    finally:
        p.kill()
        p.wait()
    wall = b["saved_at"] - a["saved_at"]
    assert wall >= stop_s
    # the budget advanced by the CPU time of the steps in between, not by the stop
    assert 0 < b["elapsed"] - a["elapsed"] < wall - stop_s / 2


def test_resume_overrides_follow_argparse_destinations(tmp_path):
    """`--resume RUN --no-channels-last` turns channels_last off (the option's name is not
    its destination), and the override is saved for later sittings."""
    from l2v_training import train as trainmod
    import argparse
    p = argparse.ArgumentParser()
    trainmod.add_args(p)
    saved = vars(p.parse_args(["--threads", "1", "--vae-min", "7"]))
    assert saved["channels_last"] is True and saved["vae_minutes"] == 7.0
    (tmp_path / "args.json").write_text(json.dumps(saved))
    argv = ["train", "--resume", str(tmp_path), "--no-channels-last", "--thr", "2"]
    args = p.parse_args(argv[1:])
    trainmod._merge_resume_args(args, argv)
    assert args.channels_last is False and args.threads == 2 and args.vae_minutes == 7.0
    again = json.loads((tmp_path / "args.json").read_text())
    assert again["channels_last"] is False and again["threads"] == 2
    assert trainmod.given_dests(argv[1:]) == {"resume", "channels_last", "threads"}
    # --smoke's overrides spare options given abbreviated too
    smoke = trainmod.apply_smoke(p.parse_args(["--smoke", "--vae-min", "5"]), ["--smoke", "--vae-min", "5"])
    assert smoke.vae_minutes == 5.0 and smoke.vae_max_steps == trainmod.SMOKE_OVERRIDES["vae_max_steps"]
