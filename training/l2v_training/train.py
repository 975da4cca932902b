"""One command that retrains the whole bundle from scratch:

    python3 -m training train --out models/ [--vae-minutes 30 --sim-minutes 15 ...]

Stages: data + split -> VAE -> triple pools (frozen VAE mean head) -> similarity MLP (two
arms: synthetic methods only / + real revisit pairs; the better one on the VALIDATION
building is shipped) -> epsilon -> export (encoder.onnx, similarity.json, reference.json)
-> evaluation on the TEST buildings -> README.md, reconstructions.png, manifest.json.
"""
from __future__ import annotations

import json
import math
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from . import bitmap as bmp
from . import data as datamod
from . import epsilon as epsmod
from . import evaluate as ev
from . import export as ex
from . import report
from . import similarity as simmod
from . import vae as vaemod

TRAINING_DIR = Path(__file__).resolve().parents[1]
SPLIT_FILE = TRAINING_DIR / "split.json"


class Logger:
    def __init__(self, path=None):
        self.fh = open(path, "a") if path else None
        self.t0 = time.time()

    def __call__(self, *a):
        msg = f"[{time.time() - self.t0:7.1f}s] " + " ".join(str(x) for x in a)
        print(msg, flush=True)
        if self.fh:
            self.fh.write(msg + "\n")
            self.fh.flush()


def load_split(smoke: bool):
    split = json.loads(SPLIT_FILE.read_text())
    if smoke:
        return split["smoke"]
    return split


def augment_spec(rng, log, i):
    s = simmod.ScanSpec(log.ranges[i], log.angle_min, log.angle_increment, log.range_max)
    if rng.random() < 0.5:
        s = s.rotated(float(rng.uniform(-math.pi, math.pi)))
    if rng.random() < 0.5:
        s = s.mirrored()
    if rng.random() < 0.3:
        n = log.n_beams
        L = int(rng.integers(max(2, int(0.15 * n)), n + 1))
        f = int(rng.integers(0, n - L + 1))
        s.first, s.last = f, f + L - 1
    return s


def train_vae(train_logs, val_logs, args, dev, run_dir, log):
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    items = np.concatenate([np.stack([np.full(len(l), k), np.arange(len(l))], 1)
                            for k, l in enumerate(train_logs)])
    vrng = np.random.default_rng(args.seed + 1)
    vitems = [(k, int(vrng.integers(len(val_logs[k])))) for k in
              vrng.integers(0, len(val_logs), size=args.vae_val_scans)]
    xv = np.zeros((len(vitems), 1, 256, 256), np.float32)
    for t, (k, i) in enumerate(vitems):
        lg = val_logs[k]
        bmp.rasterize_into(xv[t, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
    xv = torch.from_numpy(xv)
    model = vaemod.VAE().to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=args.vae_lr)
    B = args.vae_batch
    budget = args.vae_minutes * 60.0
    buf = np.zeros((B, 1, 256, 256), np.float32)
    t0 = time.time()
    step, seen, epoch = 0, 0, 0
    perm = rng.permutation(len(items))
    pos = 0
    last_ck = t0
    hist = []

    def val_loss():
        model.eval()
        tot = rec = kl = 0.0
        with torch.no_grad():
            for s in range(0, xv.shape[0], 128):
                x = xv[s:s + 128].to(dev)
                mu, lv = model.encoder(x)
                out = model.decoder(mu)
                l, r, k = vaemod.vae_loss(out, x, mu, lv)
                w = x.shape[0]
                tot += float(l) * w; rec += float(r) * w; kl += float(k) * w
        model.train()
        n = xv.shape[0]
        return tot / n, rec / n, kl / n

    while True:
        el = time.time() - t0
        if (el >= budget and step > 0) or (args.vae_max_steps and step >= args.vae_max_steps):
            break
        # cosine learning-rate decay over the time budget, to 10 %
        frac = min(1.0, el / budget)
        for g in opt.param_groups:
            g["lr"] = args.vae_lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
        if pos + B > len(perm):
            perm = rng.permutation(len(items)); pos = 0; epoch += 1
        idx = perm[pos:pos + B]; pos += B
        for t, j in enumerate(idx):
            k, i = items[j]
            augment_spec(rng, train_logs[k], i).raster(buf[t, 0])
        x = torch.from_numpy(buf).to(dev)
        out, mu, lv = model(x)
        beta = min(1.0, el / max(args.kl_warmup * budget, 1e-9)) if args.kl_warmup > 0 else 1.0
        loss, rec, kl = vaemod.vae_loss(out, x, mu, lv, kl_weight=beta)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        seen += B
        if step % args.log_every == 0 or step == 1:
            el = time.time() - t0
            log(f"vae step {step} epoch {seen / len(items):.2f} loss {float(loss.detach()):.1f} "
                f"(rec {float(rec.detach()):.1f} kl {float(kl.detach()):.1f}) {seen / el:.0f} samples/s "
                f"lr {opt.param_groups[0]['lr']:.2e} beta {beta:.2f}")
        if step % (args.log_every * 5) == 0:
            vl = val_loss()
            hist.append([step, time.time() - t0, vl[0]])
            log(f"  val loss {vl[0]:.1f} (rec {vl[1]:.1f} kl {vl[2]:.1f})")
        if time.time() - last_ck > 300:
            torch.save(model.state_dict(), run_dir / "vae.pt")
            last_ck = time.time()
    vl = val_loss()
    hist.append([step, time.time() - t0, vl[0]])
    log(f"vae done: {step} steps, {seen / len(items):.2f} epochs, {time.time() - t0:.0f}s, "
        f"val loss {vl[0]:.1f} (rec {vl[1]:.1f} kl {vl[2]:.1f})")
    torch.save(model.state_dict(), run_dir / "vae.pt")
    model = model.cpu().eval()
    return model, {"steps": step, "epochs": seen / len(items), "samples": seen,
                   "seconds": time.time() - t0, "val_loss": vl[0], "val_rec": vl[1],
                   "val_kl": vl[2], "val_history": hist, "train_scans": int(len(items))}


def make_embed_fn(vae):
    def f(x):
        with torch.no_grad():
            return vae.embed(torch.from_numpy(x))
    return f


def pick_reference(test_logs, vae, sim, seed):
    rng = np.random.default_rng(seed)
    scans = []
    specs = []
    for k in range(8):
        lg = test_logs[k % len(test_logs)]
        i = int(rng.integers(len(lg)))
        n = lg.n_beams
        if k >= 6:   # two partial windows
            L = int(rng.integers(n // 5, n // 2))
            f = int(rng.integers(0, n - L))
            first, last = f, f + L - 1
        else:
            first, last = 0, n - 1
        # SQL passes angles and range_max as real (float32): rasterize with exactly those
        # values, so l2v_encode sees the same bitmap (ranges that sit exactly on a pixel edge
        # would otherwise flip with the rounding).
        amin, ainc, rmax = (float(np.float32(v)) for v in (lg.angle_min, lg.angle_increment, lg.range_max))
        bm = bmp.rasterize(lg.ranges[i], amin, ainc, rmax, first, last)
        specs.append(bm)
        scans.append({"source": f"{Path(lg.path).parent.name}/{Path(lg.path).name}#scan={i}"
                                f" (file index {int(lg.file_index[i])})",
                      "ranges": [ex.f32(v) for v in lg.ranges[i]],
                      "angle_min": amin, "angle_increment": ainc,
                      "range_max": rmax, "first_beam": first, "last_beam": last,
                      "bitmap_sha256": bmp.bitmap_sha256(bm)})
    x = torch.from_numpy(np.stack(specs)[:, None].astype(np.float32))
    with torch.no_grad():
        e = vae.embed(x)
    for s, v in zip(scans, e):
        s["embedding"] = [ex.f32(t) for t in v.tolist()]
    pairs = []
    pair_idx = [(0, 1), (1, 0), (0, 0), (2, 3), (3, 4), (4, 5), (5, 0), (6, 0), (7, 3), (6, 7)]
    with torch.no_grad():
        for a, b in pair_idx:
            s = float(sim(e[a][None], e[b][None])[0])
            pairs.append({"a": a, "b": b, "similarity": s})
    return {"scans": scans, "pairs": pairs,
            "note": "embedding = PyTorch VAE mean head on the contract bitmap of ranges[first_beam..=last_beam]; "
                    "similarity = PyTorch MLP(query=a, row=b) on those embeddings"}, x


def run_train(args, argv):
    T0 = time.time()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    smoke = args.smoke
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="l2v-smoke-"))
    out.mkdir(parents=True, exist_ok=True)
    run_dir = Path(args.run_dir) if args.run_dir else TRAINING_DIR / "runs" / (
        ("smoke-" if smoke else "") + time.strftime("%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    log = Logger(run_dir / "log.txt")
    dev = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    log(f"laser2vec training; out={out} run={run_dir} device={dev} torch={torch.__version__} "
        f"threads={torch.get_num_threads()} smoke={smoke}")
    secs = {}

    # ---------------------------------------------------------------- data
    t = time.time()
    split = load_split(smoke)
    limit = split.get("limit")
    logs = {name: [datamod.read_log(datamod.data_dir() / p, limit) for p in split[name]]
            for name in ("train", "validation", "test")}
    for name, ls in logs.items():
        log(f"{name}: " + ", ".join(f"{l.name} ({len(l)} scans, {l.n_beams} beams, "
                                    f"range_max {l.range_max})" for l in ls))
    counts = {name: int(sum(len(l) for l in ls)) for name, ls in logs.items()}
    secs["data"] = time.time() - t

    # ---------------------------------------------------------------- VAE
    vae, vae_info = train_vae(logs["train"], logs["validation"], args, dev, run_dir, log)
    secs["vae"] = vae_info["seconds"]
    embed_fn = make_embed_fn(vae)

    # ---------------------------------------------------------------- similarity
    t = time.time()
    sim_budget = args.sim_minutes * 60.0
    pools = {}
    for m in simmod.METHODS:
        tp = time.time()
        pools[m] = simmod.build_pool(logs["train"], m, args.triples, args.seed + 10 + simmod.METHODS.index(m), embed_fn)
        log(f"train pool {m}: {0 if pools[m] is None else len(pools[m]['y'])} triples in {time.time() - tp:.0f}s")
    val_pools = {m: simmod.build_pool(logs["validation"], m, args.val_triples, args.seed + 20 + k, embed_fn)
                 for k, m in enumerate(simmod.METHODS)}
    log("validation pools: " + ", ".join(f"{m}={0 if p is None else len(p['y'])}" for m, p in val_pools.items()))
    val_emb = {lg.name: ev.embed_np(vae, ev.raster_log(lg, np.arange(len(lg)))) for lg in logs["validation"]}
    pool_seconds = time.time() - t
    arm_seconds = max(1.0, (sim_budget - pool_seconds - 30.0) / 2.0) if not smoke else 1.0

    def val_summary(model):
        acc = {m: simmod.ranking_accuracy(model, p) for m, p in val_pools.items() if p is not None}
        rr = [ev.place_retrieval(vae, model, lg, args.val_queries, args.seed + 3, emb=val_emb[lg.name])
              for lg in logs["validation"]]
        r10 = float(np.mean([r["laser2vec"]["recall@10"] for r in rr]))
        r1 = float(np.mean([r["laser2vec"]["recall@1"] for r in rr]))
        synth = float(np.mean([acc[m] for m in ("mixing", "rotation", "injection") if m in acc]))
        return {"accuracy": acc, "retrieval_recall@1": r1, "retrieval_recall@10": r10,
                "synthetic_mean": synth, "score": (3 * synth + r10) / 4.0}

    arms = {"synthetic": ["mixing", "rotation", "injection"],
            "synthetic+real": ["mixing", "rotation", "injection", "real"]}
    results = {}
    models = {}
    for arm, ms in arms.items():
        if any(pools[m] is None for m in ms):
            log(f"arm {arm}: skipped (no triples for {[m for m in ms if pools[m] is None]})")
            continue
        pool = simmod.merge_pools([pools[m] for m in ms])
        log(f"similarity arm '{arm}': {len(pool['y'])} triples, {arm_seconds:.0f}s")
        model, info = simmod.train_similarity(
            pool, arm_seconds, args.seed, batch=256, log=log,
            val_fn=lambda mdl: " ".join(f"{k}={v:.3f}" for k, v in
                                        {m: simmod.ranking_accuracy(mdl, p) for m, p in val_pools.items()
                                         if p is not None}.items()))
        vs = val_summary(model)
        info["validation"] = vs
        results[arm] = info
        models[arm] = model
        log(f"arm {arm}: validation {json.dumps(vs)}")
    chosen = max(results, key=lambda a: results[a]["validation"]["score"])
    sim = models[chosen]
    log(f"shipping similarity arm: {chosen}")
    secs["similarity"] = time.time() - t
    torch.save(sim.state_dict(), run_dir / "similarity.pt")

    # ---------------------------------------------------------------- epsilon
    t = time.time()
    erng = np.random.default_rng(args.seed + 5)
    vl = logs["validation"]
    eidx = [(k, int(erng.integers(len(vl[k])))) for k in erng.integers(0, len(vl), size=args.eps_scans)]
    xe = np.zeros((len(eidx), 1, 256, 256), np.float32)
    for tt, (k, i) in enumerate(eidx):
        bmp.rasterize_into(xe[tt, 0], vl[k].ranges[i], vl[k].angle_min, vl[k].angle_increment, vl[k].range_max)
    eps_info = epsmod.estimate_epsilon(vae, embed_fn(xe), torch.from_numpy(xe.reshape(len(xe), -1).sum(1)),
                                       dirs=args.eps_dirs, seed=args.seed, log=log)
    log(f"epsilon = {eps_info['epsilon']} (median NN distance of real embeddings {eps_info['nn_distance_median']:.3f})")
    secs["epsilon"] = time.time() - t

    # ---------------------------------------------------------------- export
    t = time.time()
    enc_path = out / "encoder.onnx"
    ex.write_encoder(vae.encoder, enc_path)
    simmod.save_json(sim, out / "similarity.json")
    # the JSON must reproduce the PyTorch model exactly
    # the shipped model is the JSON (standardisation folded into layer 1, float32); from
    # here on every number is computed with exactly those weights
    sim_json = json.loads((out / "similarity.json").read_text())
    sim_rt = simmod.from_json(sim_json).eval()
    with torch.no_grad():
        pq = val_pools["mixing"]["q"][:256]
        pa = val_pools["mixing"]["a"][:256]
        fold_err = float((sim(pq, pa) - sim_rt(pq, pa)).abs().max())
    log(f"similarity.json (folded) vs trained model: max abs diff {fold_err:.2e}")
    sim = sim_rt
    ref, xref = pick_reference(logs["test"], vae, sim, args.seed + 7)
    ex.write_json(ref, out / "reference.json")
    onnx_err = ex.check_onnx_matches_torch(enc_path, vae.encoder, xref.numpy())
    log(f"ONNX vs PyTorch on reference bitmaps: max abs diff {onnx_err:.2e}")
    lat = ex.latency_ms(enc_path, repeats=50 if smoke else 300)
    size = os.path.getsize(enc_path)
    log(f"encoder.onnx {size / 1e6:.2f} MB, latency {lat['median_ms']:.3f} ms median (1 thread)")
    secs["export"] = time.time() - t

    # ---------------------------------------------------------------- evaluation
    t = time.time()
    test_pools = {m: simmod.build_pool(logs["test"], m, args.test_triples, args.seed + 30 + k, embed_fn)
                  for k, m in enumerate(simmod.METHODS)}
    cfg = {"recon_scans": args.recon_scans, "retrieval_queries": args.test_queries,
           "rho_queries": args.rho_queries, "mnss_db": args.rho_db, "snms_db": args.rho_db}
    metrics = ev.evaluate_all(vae, sim, logs["test"], test_pools, cfg, args.seed + 40,
                              png_path=out / "reconstructions.png", log=log)
    metrics["encoder_onnx"] = {"bytes": size, **lat, "onnx_vs_torch_max_abs_diff": onnx_err}
    metrics["similarity_selection"] = {"chosen": chosen,
                                       "arms": {a: r["validation"] for a, r in results.items()},
                                       "rule": "score = (3 * mean synthetic validation accuracy "
                                               "+ validation place-retrieval recall@10) / 4"}
    metrics["vae_validation_loss"] = vae_info["val_loss"]
    secs["evaluation"] = time.time() - t
    log("metrics: " + json.dumps(metrics))

    # ---------------------------------------------------------------- manifest + README
    secs["total"] = time.time() - T0
    files = {"encoder": {"path": "encoder.onnx", "sha256": ex.sha256_file(enc_path)},
             "similarity": {"path": "similarity.json", "sha256": ex.sha256_file(out / "similarity.json")},
             "reference": {"path": "reference.json", "sha256": ex.sha256_file(out / "reference.json")}}
    mid = ex.model_id(files["encoder"]["sha256"], files["similarity"]["sha256"])
    command = "python3 -m training " + " ".join(shlex.quote(a) for a in argv)
    manifest = {
        "format_version": 1,
        "model_id": mid,
        "bitmap": {"format": bmp.FORMAT, "size": bmp.SIZE, "range_m": bmp.RANGE_M, "pixel_m": bmp.PIXEL_M},
        "embedding_dim": vaemod.LATENT,
        "files": files,
        "epsilon": eps_info["epsilon"],
        "epsilon_estimation": eps_info,
        "architecture": {"encoder": vaemod.ARCH, "similarity": simmod.ARCH,
                         "encoder_onnx": {"opset": ex.OPSET, "input": "bitmap [N,1,256,256] float32",
                                          "output": "embedding [N,32] float32 (VAE mean head)"}},
        "training": {
            "command": command,
            "data": [{"log": l.name, "file": f"{Path(l.path).parent.name}/{Path(l.path).name}",
                      "building": l.building, "scans": len(l), "beams": l.n_beams,
                      "angle_min": l.angle_min, "angle_increment": l.angle_increment,
                      "range_max": l.range_max, "time": l.time_source, "split": s}
                     for s, ls in logs.items() for l in ls],
            "data_dir": "${L2V_DATA_DIR:-<repo>/../shared/data}",
            "split": {"train": [l.building for l in logs["train"]],
                      "validation": [l.building for l in logs["validation"]],
                      "test": [l.building for l in logs["test"]],
                      "scans": counts, "file": "training/split.json"},
            "epochs": {"vae": vae_info["epochs"], "vae_steps": vae_info["steps"],
                       "similarity": {a: r["epochs"] for a, r in results.items()}},
            "seconds": secs,
            "seed": args.seed,
            "torch": torch.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "device": str(dev), "threads": torch.get_num_threads(),
            "vae": {k: v for k, v in vae_info.items() if k != "val_history"},
            "vae_loss": "sum over pixels of w*(p-t)^2, p=(hardtanh+1)/2, w=50 (t=1) / 1 (t=0); + KL",
            "vae_batch": args.vae_batch, "vae_lr": args.vae_lr, "kl_warmup": args.kl_warmup,
            "augmentation": "rotation U(-pi,pi) p=.5, mirror p=.5, beam window 15-100% p=.3",
            "similarity": {"batch": 256, "margin": 0.01, "optimizer": "Adam 1e-3",
                           "triples_per_method": args.triples, "arms": {a: {k: v for k, v in r.items() if k != "validation"}
                                                                        for a, r in results.items()},
                           "shipped_arm": chosen},
            "smoke": smoke,
        },
        "metrics": metrics,
    }
    ex.write_json(manifest, out / "manifest.json")
    report.write_readme(out / "README.md", manifest)
    ex.verify_bundle(out)
    log(f"bundle written to {out} (model_id {mid}) in {secs['total']:.0f}s")
    return out, manifest


def add_args(p):
    p.add_argument("--out", default=None, help="bundle directory (default for --smoke: a temp dir)")
    p.add_argument("--run-dir", default=None, help="checkpoints/log (default training/runs/<time>)")
    p.add_argument("--smoke", action="store_true", help="a few steps on a handful of real scans")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cpu", action="store_true", help="ignore CUDA")
    p.add_argument("--vae-minutes", type=float, default=30.0)
    p.add_argument("--vae-max-steps", type=int, default=0)
    p.add_argument("--vae-batch", type=int, default=128)
    p.add_argument("--vae-lr", type=float, default=1e-3)
    p.add_argument("--vae-val-scans", type=int, default=512)
    p.add_argument("--kl-warmup", type=float, default=0.25,
                   help="KL weight rises linearly 0 -> 1 over this fraction of the VAE budget")
    p.add_argument("--sim-minutes", type=float, default=15.0)
    p.add_argument("--triples", type=int, default=20000, help="training triples per method")
    p.add_argument("--val-triples", type=int, default=1000)
    p.add_argument("--test-triples", type=int, default=1000)
    p.add_argument("--val-queries", type=int, default=300)
    p.add_argument("--test-queries", type=int, default=300)
    p.add_argument("--recon-scans", type=int, default=1000)
    p.add_argument("--rho-queries", type=int, default=10)
    p.add_argument("--rho-db", type=int, default=400)
    p.add_argument("--eps-scans", type=int, default=128)
    p.add_argument("--eps-dirs", type=int, default=2)
    p.add_argument("--log-every", type=int, default=20)


SMOKE_OVERRIDES = dict(vae_minutes=1.0, vae_max_steps=3, vae_batch=8, vae_val_scans=16,
                       sim_minutes=0.1, triples=48, val_triples=32, test_triples=32,
                       val_queries=5, test_queries=5, recon_scans=16, rho_queries=2,
                       rho_db=210, eps_scans=8, eps_dirs=1, log_every=1)


def apply_smoke(args, argv):
    if args.smoke:
        given = {a.split("=")[0].lstrip("-").replace("-", "_") for a in argv if a.startswith("--")}
        for k, v in SMOKE_OVERRIDES.items():
            if k not in given:
                setattr(args, k, v)
    return args
