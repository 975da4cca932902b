"""``train --logs`` / ``--from``: fine-tuning on logs read through the l2v CLI.

* a few steps on a shared ROS 1 bag (no /odom or /tf: synthetic pairs, and the log says so),
  fine-tuned from the repository's ``models/`` (a bundle without weights.pt: encoder.onnx's
  weights), then again from the bundle that wrote (its weights.pt);
* a small ROS 1 bag written here, with /odom: its poses give pose pairs;
* a cut bag trains on its complete scans and says where it stopped; an unreadable one is an
  error naming the file and the byte.

The CLI is ``$L2V_CLI`` or target/release/l2v (``cargo test --release -p l2v-cli`` builds it,
scripts/test.sh runs that first); without either these tests skip.
"""
import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO
from l2v_training import export as ex
from l2v_training import logs as logsmod


@pytest.fixture(scope="module")
def cli():
    p = os.environ.get("L2V_CLI") or str(REPO / "target" / "release" / "l2v")
    if not Path(p).is_file():
        pytest.skip(f"no l2v CLI at {p} (cargo build --release -p l2v-cli, or set L2V_CLI)")
    return p


def _train(args, tmp, name):
    run, out = tmp / f"{name}-run", tmp / f"{name}-bundle"
    cmd = [sys.executable, "-m", "training", "train", "--smoke", "--threads", "1",
           "--out", str(out), "--run-dir", str(run)] + args
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, (run / "log.txt").read_text()


def test_fine_tune_on_a_shared_bag(data_dir, cli, tmp_path):
    bag = data_dir / "rosbag1" / "scans_demo.bag"
    out, log = _train(["--logs", str(bag), "--from", str(REPO / "models")], tmp_path, "a")
    assert "log rosbag1/scans_demo/front_scan: 75 scans, 726 beams" in log
    assert "synthetic pairs only (poses: none: the bag has no /odom or /tf)" in log
    assert "fine-tuning from" in log and "encoder.onnx (encoder only" in log and "encoder frozen" in log
    man = ex.verify_bundle(out)
    tr = man["training"]
    assert tr["logs"]["files"] == [str(bag)] and not any(tr["logs"]["pose_pairs"].values())
    assert tr["fine_tuned_from"].startswith(str(REPO / "models"))
    assert (out / "weights.pt").is_file() and tr["weights"]["sha256"] == ex.sha256_file(out / "weights.pt")
    assert tr["epochs"]["vae_steps"] == 3
    # a bundle with weights.pt fine-tunes from all of its VAE (no frozen warm-up)
    out2, log2 = _train(["--logs", str(bag), "--topic", "/front_scan", "--from", str(out)], tmp_path, "b")
    assert f"fine-tuning from {out / 'weights.pt'} (encoder and decoder)" in log2 and "encoder frozen" not in log2
    assert "rear_scan" not in log2
    ex.verify_bundle(out2)


# ------------------------------------------------------------------ a ROS 1 bag with /odom

LASER_MD5 = "90c7ef2dc6895d81024acba2ac42f369"
ODOM_MD5 = "cd5e73d190d741a2f92e81eda573aca7"


def _record(fields, data):
    h = b"".join(struct.pack("<I", len(k) + 1 + len(v)) + k.encode() + b"=" + v for k, v in fields)
    return struct.pack("<I", len(h)) + h + struct.pack("<I", len(data)) + data


def _header(seq, t, frame):
    sec, nsec = int(t), int(round((t - int(t)) * 1e9))
    return struct.pack("<III", seq, sec, nsec) + struct.pack("<I", len(frame)) + frame.encode()


def _ray_box(x, y, a, w=12.0, h=8.0):
    """Distance from (x, y) along angle a to the walls of a w x h room with a pillar."""
    best = math.inf
    dx, dy = math.cos(a), math.sin(a)
    for (x0, y0, x1, y1) in [(0, 0, w, 0), (w, 0, w, h), (w, h, 0, h), (0, h, 0, 0),
                             (5, 3.5, 7, 3.5), (7, 3.5, 7, 4.5), (7, 4.5, 5, 4.5), (5, 4.5, 5, 3.5),
                             (2, 6, 3, 7), (9, 1, 10, 2)]:
        ex_, ey = x1 - x0, y1 - y0
        den = dx * ey - dy * ex_
        if abs(den) < 1e-12:
            continue
        t = ((x0 - x) * ey - (y0 - y) * ex_) / den
        u = ((x0 - x) * dy - (y0 - y) * dx) / den
        if t > 0 and 0 <= u <= 1:
            best = min(best, t)
    return best


def write_odom_bag(path, laps=3, per_lap=80):
    """A robot driving an oval around the pillar `laps` times (revisits), a 181-beam laser
    on /scan (frame laser) and /odom (base_link in odom) at each scan, no /tf."""
    conns = [(0, "/scan", "sensor_msgs/LaserScan", LASER_MD5), (1, "/odom", "nav_msgs/Odometry", ODOM_MD5)]
    out = b"#ROSBAG V2.0\n" + _record([("op", b"\x03"), ("index_pos", bytes(8)), ("conn_count", struct.pack("<I", 2)),
                                       ("chunk_count", bytes(4))], b" " * 16)
    for c, topic, kind, md5 in conns:
        data = b"".join(struct.pack("<I", len(k) + 1 + len(v)) + k.encode() + b"=" + v.encode()
                        for k, v in [("topic", topic), ("type", kind), ("md5sum", md5)])
        out += _record([("op", b"\x07"), ("conn", struct.pack("<I", c)), ("topic", topic.encode())], data)
    n = laps * per_lap
    for k in range(n):
        t = 1000.0 + k * 0.5
        phi = 2 * math.pi * k / per_lap
        x, y, th = 6 + 4 * math.cos(phi), 4 + 2.5 * math.sin(phi), phi + math.pi / 2
        time = struct.pack("<II", int(t), int(round((t - int(t)) * 1e9)))
        odo = _header(k, t, "odom") + struct.pack("<I", 9) + b"base_link" + struct.pack(
            "<7d", x, y, 0.0, 0.0, 0.0, math.sin(th / 2), math.cos(th / 2)) + bytes(8 * (36 + 6 + 36))
        out += _record([("op", b"\x02"), ("conn", struct.pack("<I", 1)), ("time", time)], odo)
        inc = math.pi / 180
        ranges = [min(_ray_box(x, y, th - math.pi / 2 + i * inc), 30.0) for i in range(181)]
        scan = _header(k, t + 0.01, "laser") + struct.pack("<7f", -math.pi / 2, math.pi / 2, inc, 0.0, 0.1, 0.02, 30.0)
        scan += struct.pack("<I", 181) + struct.pack("<181f", *ranges) + struct.pack("<I", 0)
        out += _record([("op", b"\x02"), ("conn", struct.pack("<I", 0)), ("time", time)], scan)
    Path(path).write_bytes(out)


def test_a_bag_with_odom_trains_pose_pairs(cli, tmp_path):
    bag = tmp_path / "odom.bag"
    write_odom_bag(bag)
    info = subprocess.run([cli, "info", str(bag)], capture_output=True, text=True, check=True).stdout
    assert "poses: /odom: 240 of 240 scans posed as base_link in odom (1 transform), by header stamps" in info, info
    msgs = []
    lg, = logsmod.read_logs([bag], log=msgs.append)
    assert lg.pose_truth and len(lg) == 240 and lg.n_beams == 181
    # the scan is 0.01 s after the first odometry, 0.49 s before the second: interpolated
    phi = 2 * math.pi / 80
    want = (10 + 0.02 * (6 + 4 * math.cos(phi) - 10), 4 + 0.02 * 2.5 * math.sin(phi))
    assert abs(lg.poses[0][0] - want[0]) < 1e-6 and abs(lg.poses[0][1] - want[1]) < 1e-6, lg.poses[0]
    assert any("pose pairs from its poses (/odom: 240 of 240 scans posed" in m for m in msgs), msgs
    out, log = _train(["--logs", str(bag), "--logs-limit", "240"], tmp_path, "odom")
    assert "NO pose ground truth" not in log
    man = ex.verify_bundle(out)
    assert all(man["training"]["logs"]["pose_pairs"].values())
    places = man["training"]["vae"]["places"]
    assert places["rosbag1/odom/scan#train"]["revisit_pairs"] > 0, places


def test_a_cut_bag_trains_on_its_complete_scans_and_an_unreadable_log_names_the_byte(data_dir, cli, tmp_path):
    src = (data_dir / "rosbag1" / "scans_demo.bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(src[: len(src) // 2])
    said = []
    got = logsmod.read_logs([cut], log=said.append)
    assert got and all(len(lg) > 0 for lg in got), said
    assert any("truncated" in m and f"ends at byte {len(src) // 2}" in m for m in said), said
    # a file that is no bag past its magic line: an error naming the file and the byte
    bad = tmp_path / "bad.bag"
    bad.write_bytes(b"#ROSBAG V2.0\n" + b"\xff" * 64)
    with pytest.raises(SystemExit) as e:
        logsmod.read_logs([bad], log=lambda *a: None)
    msg = str(e.value)
    assert str(bad) in msg and "byte" in msg, msg
    # and through the command: exit status 1, the message on stderr
    r = subprocess.run([sys.executable, "-m", "training", "train", "--smoke", "--threads", "1", "--logs", str(bad),
                        "--run-dir", str(tmp_path / "run")], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 1 and f"cannot read log {bad}: " in r.stderr and "byte" in r.stderr, r.stderr[-2000:]


def test_an_interrupted_logs_run_resumes(data_dir, cli, tmp_path):
    """Killed (SIGKILL) mid-VAE, a --logs --from run resumes from its checkpoint with the
    logs and the bundle of its args.json."""
    import time
    import torch
    bag = data_dir / "rosbag1" / "laser_scan_matcher_demo.bag"
    run, out = tmp_path / "run", tmp_path / "bundle"
    cmd = [sys.executable, "-m", "training", "train", "--smoke", "--threads", "1", "--out", str(out),
           "--run-dir", str(run), "--logs", str(bag), "--from", str(REPO / "models"), "--vae-max-steps", "40",
           "--vae-batch", "4", "--vae-minutes", "30", "--checkpoint-minutes", "0", "--log-every", "50"]
    p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ck = run / "vae_ckpt.pt"

    def step():
        try:
            return torch.load(ck, map_location="cpu", weights_only=False)["step"]
        except Exception:
            return -1
    t0 = time.time()
    try:
        while step() < 3:
            assert p.poll() is None, "training ended before it could be interrupted"
            assert time.time() - t0 < 300, "no checkpoint after 300 s"
            time.sleep(0.2)
    finally:
        p.kill()
        p.wait()
    k = step()
    assert 3 <= k < 40
    r = subprocess.run([sys.executable, "-m", "training", "train", "--resume", str(run), "--checkpoint-minutes", "5"],
                       cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    log = (run / "log.txt").read_text()
    assert f"resumed VAE at step {k} ({4 * k} samples" in log
    assert log.count("log rosbag1/laser_scan_matcher_demo/scan: 150 scans") == 2     # read again
    man = ex.verify_bundle(out)
    assert man["training"]["epochs"]["vae_steps"] == 40 and len(man["training"]["sittings"]) == 2
    assert man["training"]["logs"]["files"] == [str(bag)]
