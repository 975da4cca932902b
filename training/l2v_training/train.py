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
from . import checkpoint as ckpt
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


def _rng_state(rng):
    return rng.bit_generator.state


def _set_rng_state(rng, st):
    rng.bit_generator.state = st


class Bank:
    """Memory bank for hard negatives: the current VAE mean of every (unaugmented) train
    scan, recomputed every ``--bank-minutes`` (bf16 autocast, like training)."""

    def __init__(self, logs, caches):
        self.logs, self.caches = logs, caches
        self.embs = None

    @torch.no_grad()
    def refresh(self, model, dev, bf16, batch=256):
        was = model.training
        model.eval()
        out = []
        buf = np.zeros((batch, 1, bmp.SIZE, bmp.SIZE), np.float32)
        for lg, c in zip(self.logs, self.caches):
            parts = []
            for s in range(0, len(lg), batch):
                idx = np.arange(s, min(len(lg), s + batch))
                c.fill(buf[:len(idx)], idx)
                x = torch.from_numpy(buf[:len(idx)]).to(dev)
                with vaemod.autocast(bf16 and dev.type == "cpu"):
                    parts.append(model.encoder(x)[0].float().cpu().numpy())
            out.append(np.concatenate(parts))
        model.train(was)
        self.embs = out
        return out


@torch.no_grad()
def embed_cached(model, cache, n, dev, batch=256):
    """fp32 VAE means of the unaugmented scans 0..n-1 (what the exported encoder computes)."""
    was = model.training
    model.eval()
    buf = np.zeros((batch, 1, bmp.SIZE, bmp.SIZE), np.float32)
    out = []
    for s in range(0, n, batch):
        idx = np.arange(s, min(n, s + batch))
        cache.fill(buf[:len(idx)], idx)
        out.append(model.encoder(torch.from_numpy(buf[:len(idx)]).to(dev))[0].float().cpu())
    model.train(was)
    return torch.cat(out)


def vae_step(model, head, opt, sampler, rng, buf, dev, cl, bf16, beta, metric_weight, recon_weight=1.0):
    """One optimizer step of the VAE stage on a batch of ``len(buf)`` bitmaps drawn by
    ``sampler`` (reconstruction + KL at weight ``beta``, + the InfoNCE pair loss).  Returns
    the losses, the batch's means and the pair kinds drawn."""
    specs, logk, scan, partner, kinds = sampler.sample(rng, len(buf))
    for t, sp in enumerate(specs):
        sp.raster(buf[t, 0])
    x = torch.from_numpy(buf).to(dev)
    if cl:
        x = vaemod.to_channels_last(x)
    with vaemod.autocast(bf16 and dev.type == "cpu"):
        zraw, mu, lv = model(x)
        loss, rec, kl = vaemod.fused_vae_loss(zraw, x, mu, lv, kl_weight=beta)
        # --recon-weight < 1 makes the pair loss lead the encoder; the decoder's parameters see
        # only the VAE loss, and Adam's steps do not depend on its scale, so it keeps learning
        # (the epsilon estimate decodes)
        loss = recon_weight * loss
        if metric_weight > 0:
            ok = torch.from_numpy(sampler.negative_mask(logk, scan, partner))
            nce, acc = vaemod.pair_nce_loss(mu, torch.from_numpy(partner), ok.to(dev), head,
                                            sphere=float(model.encoder.sphere))
            loss = loss + metric_weight * nce
        else:
            nce = acc = torch.zeros(())
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss, rec, kl, nce, acc, mu, kinds


def train_vae(train_logs, val_logs, args, dev, run_dir, log, stop, heartbeat=lambda: None):
    """The VAE of the paper (reconstruction 50:1 + KL) plus, with ``--metric-weight`` > 0, an
    InfoNCE loss on the mean over pose-based pairs (``places.PairSampler``).  Resumes from
    ``run_dir/vae_ckpt.pt`` if it exists."""
    from . import places
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    widths = tuple(int(v) for v in args.widths.split("/"))
    bf16 = args.precision == "bf16"
    cl = args.channels_last
    B = args.vae_batch
    budget = args.vae_minutes * 60.0
    t_setup = time.time()
    # --pos-radius / --pos-heading: the positives' definition for training only (validation keeps
    # the evaluation's 1.5 m / 45 deg)
    pos_m = getattr(args, "pos_radius", places.RADIUS_M)
    pos_deg = getattr(args, "pos_heading", places.HEADING_DEG)
    indexes = [places.PlaceIndex(l, radius=pos_m, heading_deg=pos_deg) for l in train_logs]
    log(f"pose pairs (within {pos_m} m and {pos_deg:.0f} deg; revisit = separated "
        f"in time; hard negatives > {places.FAR_M} m):")
    sampler = places.PairSampler(train_logs, indexes, weight_power=args.log_weight_power,
                                 p_subset=args.p_subset, p_revisit=args.p_revisit,
                                 p_inject=getattr(args, "p_inject", 0.0),
                                 p_moved=getattr(args, "p_moved", 0.0), log=log)
    caches = [places.PixelCache(l) for l in train_logs]
    val_caches = [places.PixelCache(l) for l in val_logs]
    bank = Bank(train_logs, caches)
    n_items = int(sum(len(l) for l in train_logs))
    vrng = np.random.default_rng(args.seed + 1)
    vitems = [(k, int(vrng.integers(len(val_logs[k])))) for k in
              vrng.integers(0, len(val_logs), size=args.vae_val_scans)]
    xv = np.zeros((len(vitems), 1, 256, 256), np.float32)
    for t, (k, i) in enumerate(vitems):
        lg = val_logs[k]
        bmp.rasterize_into(xv[t, 0], lg.ranges[i], lg.angle_min, lg.angle_increment, lg.range_max)
    xv = torch.from_numpy(xv)
    val_q = [ev.revisit_queries(lg, args.val_queries, args.seed + 3) for lg in val_logs]
    log(f"vae setup {time.time() - t_setup:.0f}s; validation: {len(vitems)} scans for the loss, "
        f"{sum(len(q) for q in val_q)} revisit queries")

    sphere = getattr(args, "mean_sphere", None)
    model = vaemod.VAE(widths, sphere or 0.0).to(dev)
    freeze_s = 0.0
    init = getattr(args, "_init", None)
    if init is not None:                # --from: the bundle's weights (logs.bundle_weights)
        sd, decoder_ok, what = init
        model.load_state_dict({k: v.to(dev) for k, v in sd.items()}, strict=decoder_ok)
        if sphere is not None:              # this run's choice; else the bundle's
            model.encoder.sphere.fill_(sphere)
        if not decoder_ok:
            # an untrained decoder's gradients would wreck the encoder: it learns alone first
            freeze_s = args.from_freeze * budget
        log(f"fine-tuning from {what}" + (f"; encoder frozen for the first {freeze_s:.0f}s "
                                          f"(--from-freeze {args.from_freeze}) while the decoder learns" if freeze_s else ""))
    head = vaemod.MetricHead(args.metric_tau, args.metric_floor).to(dev)
    if cl:
        model = model.to(memory_format=torch.channels_last)
    model.decoder.raw_output = True
    opt = torch.optim.Adam(model.parameters(), lr=args.vae_lr)
    step, seen, elapsed0 = 0, 0, 0.0
    hist, best = [], None
    ck_path = run_dir / "vae_ckpt.pt"
    if ck_path.exists():
        ck = ckpt.load_torch(ck_path)
        model.load_state_dict(ck["model"])
        head.load_state_dict(ck["head"])
        opt.load_state_dict(ck["opt"])
        step, seen, elapsed0 = ck["step"], ck["seen"], ck["elapsed"]
        hist, best = ck["hist"], ck["best"]
        _set_rng_state(rng, ck["numpy_rng"])
        torch.set_rng_state(ck["torch_rng"])
        log(f"resumed VAE at step {step} ({seen} samples, {elapsed0 / 60:.1f} of {budget / 60:.1f} min done)")

    def save_ck(reason):
        ckpt.save_torch({"model": model.state_dict(), "head": head.state_dict(), "opt": opt.state_dict(),
                         "step": step, "seen": seen, "elapsed": elapsed(), "hist": hist, "best": best,
                         "numpy_rng": _rng_state(rng), "torch_rng": torch.get_rng_state(),
                         "widths": widths, "saved_at": time.time(), "reason": reason}, ck_path)
        heartbeat()

    def val_loss():
        model.eval()
        model.decoder.raw_output = False
        tot = rec = kl = 0.0
        with torch.no_grad():
            for s in range(0, xv.shape[0], 128):
                x = xv[s:s + 128].to(dev)
                mu, lv = model.encoder(x)
                out = model.decoder(mu)
                l, r, k = vaemod.vae_loss(out, x, mu, lv)
                w = x.shape[0]
                tot += float(l) * w; rec += float(r) * w; kl += float(k) * w
        model.decoder.raw_output = True
        model.train()
        n = xv.shape[0]
        return tot / n, rec / n, kl / n

    table3 = getattr(args, "val_table3", False) and not args.smoke
    if table3:
        from . import partial
        templates = partial.load_templates(datamod.data_dir())

    class _Enc:                     # partial.table3_set's encoder: this model's means
        @staticmethod
        def embed(x):
            with torch.no_grad():
                return model.encoder(torch.from_numpy(x).to(dev))[0].float().cpu()

    def val_recall():
        rs, t3 = [], []
        was = model.training
        model.eval()
        for lg, c, q in zip(val_logs, val_caches, val_q):
            emb = embed_cached(model, c, len(lg), dev)
            rs.append(ev.revisit_recall(lg, ev.l2_scorer(emb), q))
            if table3:
                # the same injections every time (seed), embedded by the current encoder
                tset = partial.table3_set(_Enc, lg, templates, seed=args.seed + 5, log=lambda *_: None)
                t3.append(partial.table3_precision(partial.l2_score, emb, tset)["mean"])
        model.train(was)
        out = {"recall@1": float(np.mean([r["recall@1"] for r in rs])),
               "recall@10": float(np.mean([r["recall@10"] for r in rs]))}
        if t3:
            out["table3_identical"] = float(np.mean([t["identical"] for t in t3]))
            out["table3_noised"] = float(np.mean([t["noised"] for t in t3]))
        return out

    def selection_score(vr):
        # --val-table3: revisits and partial-scan queries count alike (issue 11's must-shows)
        if "table3_identical" in vr:
            return (vr["recall@10"] + vr["table3_identical"] + vr["table3_noised"]) / 3.0
        return vr["recall@10"]

    def fmt(vr):
        t = (f"; Table III-like (L2) identical {vr['table3_identical']:.3f} noised {vr['table3_noised']:.3f}"
             if "table3_identical" in vr else "")
        return f"@1 {vr['recall@1']:.3f} @10 {vr['recall@10']:.3f}{t}"

    # the budget's clock: wall time, or this process's CPU time ("cpu": a run niced on a shared
    # machine, or stopped with SIGSTOP, has its schedule advance only with the work it did)
    clock = time.process_time if args.vae_clock == "cpu" else time.time
    t_sit = clock()

    def elapsed():
        return elapsed0 + (clock() - t_sit)

    if args.metric_weight > 0 and args.p_hard_bank:
        tb = time.time()
        sampler.banks = bank.refresh(model, dev, bf16)
        log(f"memory bank of {n_items} train embeddings in {time.time() - tb:.0f}s")
    if table3 and step == 0:
        vr = val_recall()
        hist.append({"step": 0, "seconds": 0.0, **{f"val_{k}": v for k, v in vr.items()}})
        log(f"  validation at the start: revisit recall (L2 on embeddings) {fmt(vr)}")
    last_ck = last_bank = last_val = time.time()
    kinds_tot = {}
    buf = np.zeros((B, 1, 256, 256), np.float32)
    while True:
        el = elapsed()
        if (el >= budget and step > 0) or (args.vae_max_steps and step >= args.vae_max_steps):
            break
        if stop.set:
            save_ck("signal")
            log(f"interrupted at VAE step {step}: checkpoint written to {ck_path}")
            raise ckpt.Interrupted("vae")
        # cosine learning-rate decay over the time budget, to 10 %
        frac = min(1.0, el / budget)
        for g in opt.param_groups:
            g["lr"] = args.vae_lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
        frozen = el < freeze_s
        for p_ in model.encoder.parameters():
            p_.requires_grad_(not frozen)
        beta = min(1.0, el / max(args.kl_warmup * budget, 1e-9)) if args.kl_warmup > 0 else 1.0
        loss, rec, kl, nce, acc, mu, kinds = vae_step(model, head, opt, sampler, rng, buf, dev, cl, bf16,
                                                      beta, args.metric_weight, getattr(args, "recon_weight", 1.0))
        for k, v in kinds.items():
            kinds_tot[k] = kinds_tot.get(k, 0) + v
        step += 1
        seen += B
        if step % args.log_every == 0 or step == 1:
            el = elapsed()
            log(f"vae step {step} epoch {seen / n_items:.2f} loss {float(loss.detach()):.1f} "
                f"(rec {float(rec.detach()):.1f} kl {float(kl.detach()):.1f} nce {float(nce.detach()):.3f} "
                f"acc {float(acc):.2f} mean d2 {float(((mu.detach()[:, None] - mu.detach()[None]) ** 2).sum(-1).mean()):.2f}) "
                f"{B * step / max(el, 1e-9):.0f} samples/s "
                f"lr {opt.param_groups[0]['lr']:.2e} beta {beta:.2f} [{el / 60:.1f}/{budget / 60:.1f} min]")
        if step % (args.log_every * 5) == 0:
            vl = val_loss()
            hist.append({"step": step, "seconds": elapsed(), "val_loss": vl[0]})
            log(f"  val loss {vl[0]:.1f} (rec {vl[1]:.1f} kl {vl[2]:.1f}); pairs so far {kinds_tot}")
        if args.val_minutes > 0 and time.time() - last_val > args.val_minutes * 60:
            vr = val_recall()
            hist.append({"step": step, "seconds": elapsed(), **{f"val_{k}": v for k, v in vr.items()}})
            log(f"  validation revisit recall (L2 on embeddings) {fmt(vr)}")
            # model selection on the VALIDATION building, once the KL weight has reached 1
            if beta >= 1.0 and (best is None or selection_score(vr) >= selection_score(best)):
                best = {"step": step, **vr}
                ckpt.save_torch(model.state_dict(), run_dir / "vae_best.pt")
            last_val = time.time()
        if args.metric_weight > 0 and args.p_hard_bank and time.time() - last_bank > args.bank_minutes * 60:
            sampler.banks = bank.refresh(model, dev, bf16)
            last_bank = time.time()
        if time.time() - last_ck > args.checkpoint_minutes * 60:
            save_ck("periodic")
            last_ck = time.time()
    vl = val_loss()
    vr = val_recall()
    hist.append({"step": step, "seconds": elapsed(), "val_loss": vl[0], **{f"val_{k}": v for k, v in vr.items()}})
    chosen = "final"
    if best is not None and selection_score(best) > selection_score(vr) and (run_dir / "vae_best.pt").exists():
        model.load_state_dict(ckpt.load_torch(run_dir / "vae_best.pt"))
        chosen = f"step {best['step']}"
        vl = val_loss()
        vr = {k: v for k, v in best.items() if k != "step"}
    save_ck("done")
    log(f"vae done: {step} steps, {seen / n_items:.2f} epochs, {elapsed():.0f}s, val loss {vl[0]:.1f} "
        f"(rec {vl[1]:.1f} kl {vl[2]:.1f}), validation revisit recall (L2) {fmt(vr)}; "
        f"using the {chosen} model; pairs {kinds_tot}")
    model = model.cpu().to(memory_format=torch.contiguous_format).eval()
    model.decoder.raw_output = False
    for p_ in model.parameters():       # plain NCHW weights for export / evaluation
        p_.data = p_.data.contiguous()
    info = {"steps": step, "epochs": seen / n_items, "samples": seen,
            "seconds": elapsed(), "clock": args.vae_clock, "val_loss": vl[0], "val_rec": vl[1], "val_kl": vl[2],
            "val_revisit_l2": vr, "selected": chosen, "best": best, "val_history": hist,
            "train_scans": n_items, "widths": list(widths), "precision": args.precision,
            "channels_last": cl, "metric_weight": args.metric_weight, "tau": float(head.tau().detach()),
            "mean_sphere": float(model.encoder.sphere), "recon_weight": getattr(args, "recon_weight", 1.0),
            "pairs": kinds_tot, "places": {l.name: ix.summary() for l, ix in zip(train_logs, indexes)}}
    return model, info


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
    # the pairs are scored by PyTorch on the network as exported (similarity.json), not on the
    # trained module: that one standardises its input before the first layer, the file has
    # the standardisation folded in and rounded to float32, and the two differ by up to ~1e-5
    # (a smoke bundle once failed the 1e-5 parity check of numpy against it).  On the same
    # weights PyTorch, numpy and Rust differ only in the order of summation (~1e-12 on the
    # shipped bundle, but up to ~1.2e-5 on smoke models: the 1e-5 check is still flaky).
    shipped = simmod.exported(sim)
    with torch.no_grad():
        for a, b in pair_idx:
            s = float(shipped(e[a][None], e[b][None])[0])
            pairs.append({"a": a, "b": b, "similarity": s})
    return {"scans": scans, "pairs": pairs,
            "note": "embedding = PyTorch VAE mean head on the contract bitmap of ranges[first_beam..=last_beam]; "
                    "similarity = PyTorch MLP(query=a, row=b) on those embeddings"}, x


def _arm_methods(arm):
    return {"paper": simmod.PAPER_METHODS, "v2": simmod.V2_METHODS}[arm]


def similarity_stage(logs, vae, args, run_dir, state, log, stop):
    """Triple pools (frozen VAE, fp32 embeddings as exported), then one MLP per arm:
    ``paper`` = the paper's three synthetic methods, margin ranking, random init;
    ``v2`` = those + identical / subset / revisit triples with hard negatives, margin ranking
    + calibration BCE, distance-like init.  Pools and finished arms are saved in the run
    directory (a resumed run reuses them).  The arm with the best validation score is
    shipped: score = mean(revisit recall@1, recall@10, self-match rate) of the MLP on the
    VALIDATION building."""
    from . import places
    t = time.time()
    embed_fn = make_embed_fn(vae)
    arms = [a.strip() for a in args.sim_arms.split(",") if a.strip()]
    pools_path = run_dir / "pools.pt"
    if pools_path.exists():
        saved = ckpt.load_torch(pools_path)
        pools, val_pools = saved["train"], saved["validation"]
        log(f"similarity: pools loaded from {pools_path}")
    else:
        def contexts(ls):
            ctxs = []
            for lg in ls:
                ix = places.PlaceIndex(lg)
                bank = ev.embed_np(vae, ev.raster_log(lg, np.arange(len(lg)))).numpy() if ix.ok else None
                ctxs.append({"index": ix, "bank": bank})
                if not ix.ok:
                    log(f"  {lg.name}: no pose ground truth -> no revisit triples, random negatives")
            return ctxs
        tctx = contexts(logs["train"])
        need = sorted({m for a in arms for m in _arm_methods(a)}, key=simmod.METHODS.index)
        pools = {}
        for m in need:
            if stop.set:
                raise ckpt.Interrupted("pools")
            tp = time.time()
            pools[m] = simmod.build_pool(logs["train"], m, args.triples, args.seed + 10 + simmod.METHODS.index(m),
                                         embed_fn, ctxs=tctx)
            log(f"train pool {m}: {0 if pools[m] is None else len(pools[m]['y'])} triples in {time.time() - tp:.0f}s")
        vctx = contexts(logs["validation"])
        val_pools = {m: simmod.build_pool(logs["validation"], m, args.val_triples, args.seed + 20 + k, embed_fn,
                                          ctxs=vctx)
                     for k, m in enumerate(simmod.METHODS)}
        ckpt.save_torch({"train": pools, "validation": val_pools}, pools_path)
        state["stages"]["pools"] = {"seconds": time.time() - t}
        getattr(args, "_heartbeat", lambda: None)()
    log("validation pools: " + ", ".join(f"{m}={0 if p is None else len(p['y'])}" for m, p in val_pools.items()))
    val_emb = {lg.name: ev.embed_np(vae, ev.raster_log(lg, np.arange(len(lg)))) for lg in logs["validation"]}
    pool_seconds = state["stages"].get("pools", {}).get("seconds", time.time() - t)
    sim_budget = args.sim_minutes * 60.0
    # the pools' time depends on the machine's load: each arm gets at least --sim-arm-minutes
    arm_seconds = max(args.sim_arm_minutes * 60.0, (sim_budget - pool_seconds - 30.0 * len(arms)) / len(arms)) \
        if not args.smoke else 1.0

    def val_summary(model):
        acc = {m: simmod.ranking_accuracy(model, p) for m, p in val_pools.items() if p is not None}
        reps = [ev.validation_report(lg, val_emb[lg.name], model, args.val_queries, args.seed + 3)
                for lg in logs["validation"]]
        mean = lambda f: float(np.mean([f(r) for r in reps]))
        r1 = mean(lambda r: r["laser2vec"]["recall@1"])
        r10 = mean(lambda r: r["laser2vec"]["recall@10"])
        sm = mean(lambda r: r["laser2vec"]["self_match_rate"])
        synth = float(np.mean([acc[m] for m in simmod.PAPER_METHODS if m in acc]))
        return {"accuracy": acc, "retrieval_recall@1": r1, "retrieval_recall@10": r10,
                "self_match_rate": sm, "synthetic_mean": synth, "reports": reps,
                "score": (r1 + r10 + sm) / 3.0}

    results, models = {}, {}
    for arm in arms:
        ms = _arm_methods(arm)
        arm_path = run_dir / f"sim_{arm}.pt"
        if arm_path.exists():
            saved = ckpt.load_torch(arm_path)
            model = simmod.SimilarityMLP()
            model.load_state_dict(saved["model"])
            results[arm], models[arm] = saved["info"], model.eval()
            log(f"arm {arm}: loaded from {arm_path}")
            continue
        missing = [m for m in ms if pools.get(m) is None]
        if len(missing) == len(ms):
            log(f"arm {arm}: skipped (no triples)")
            continue
        if missing:
            log(f"arm {arm}: no triples for {missing} in these logs, trained without them")
        pool = simmod.merge_pools([pools[m] for m in ms if pools.get(m) is not None])
        v2 = arm == "v2"
        log(f"similarity arm '{arm}': {len(pool['y'])} triples, {arm_seconds:.0f}s, "
            f"bce {args.sim_bce_weight if v2 else 0}, distance init and monotone {v2}")
        model, info = simmod.train_similarity(
            pool, arm_seconds, args.seed, batch=256, log=log,
            bce_weight=args.sim_bce_weight if v2 else 0.0, distance_init=v2, monotone=v2, stop=stop,
            val_fn=lambda mdl: " ".join(f"{k}={v:.3f}" for k, v in
                                        {m: simmod.ranking_accuracy(mdl, p) for m, p in val_pools.items()
                                         if p is not None}.items()))
        info["methods"] = [m for m in ms if pools.get(m) is not None]
        info["validation"] = val_summary(model)
        results[arm], models[arm] = info, model
        ckpt.save_torch({"model": model.state_dict(), "info": info}, arm_path)
        getattr(args, "_heartbeat", lambda: None)()
        log(f"arm {arm}: validation " + json.dumps({k: v for k, v in info["validation"].items() if k != "reports"}))
    chosen = max(results, key=lambda a: results[a]["validation"]["score"])
    log(f"shipping similarity arm: {chosen}")
    torch.save(models[chosen].state_dict(), run_dir / "similarity.pt")
    return models[chosen], chosen, results, val_pools, pool_seconds


def given_dests(train_argv):
    """The destinations of the options given to ``train`` (the arguments after the word), as
    argparse itself resolves them: ``--no-channels-last`` sets ``channels_last``, ``--vae-min``
    ``vae_minutes``.  The same parser with every default suppressed keeps only what was given."""
    import argparse
    p = argparse.ArgumentParser(add_help=False)
    add_args(p)
    for action in p._actions:
        action.default = argparse.SUPPRESS
    return set(vars(p.parse_args(train_argv)))


def _merge_resume_args(args, argv):
    """Options of the run being resumed, overridden by the ones given with --resume."""
    path = Path(args.resume) / "args.json"
    if (Path(args.resume) / "snapshot.json").exists():
        raise SystemExit(f"{args.resume} is a run snapshot (snapshot.json): restore it first, "
                         f"python3 -m training restore {args.resume} NEW_RUN_DIR, then train --resume NEW_RUN_DIR")
    saved = ckpt.read_json(path)
    given = given_dests(argv[1:])
    for k, v in saved.items():
        if k not in given and k != "resume":
            setattr(args, k, v)
    args.run_dir = str(Path(args.resume))
    # the overrides stay in force for later sittings too
    merged = {k: v for k, v in vars(args).items() if not k.startswith("_") and k != "resume"}
    if merged != {k: v for k, v in saved.items() if k != "resume"}:
        ckpt.write_json(merged, path)
    return args


def run_train(args, argv):
    T0 = time.time()
    stop = ckpt.StopFlag().install()
    command = "python3 -m training " + " ".join(shlex.quote(a) for a in argv)
    if args.resume:
        _merge_resume_args(args, argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    smoke = args.smoke
    if args.from_bundle:
        from . import logs as logsmod
        widths, sd, decoder_ok, what = logsmod.bundle_weights(args.from_bundle)
        args.widths = "/".join(str(w) for w in widths)
        args._init = (sd, decoder_ok, what)
    if not args.out:
        args.out = tempfile.mkdtemp(prefix="l2v-smoke-")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    run_dir = Path(args.run_dir) if args.run_dir else TRAINING_DIR / "runs" / (
        ("smoke-" if smoke else "") + time.strftime("%Y%m%d-%H%M%S"))
    run_dir.mkdir(parents=True, exist_ok=True)
    log = Logger(run_dir / "log.txt")
    state_path = run_dir / "state.json"
    if args.resume:
        if not state_path.exists():
            raise SystemExit(f"{run_dir}: no state.json, not a run directory")
        state = ckpt.read_json(state_path)
        log(f"=== resuming {run_dir} (sitting {len(state['sittings']) + 1}; stages done: "
            f"{[k for k, v in state['stages'].items() if v.get('done')]})")
    else:
        if state_path.exists():
            raise SystemExit(f"{run_dir} already holds a run: use --resume {run_dir}")
        state = {"stages": {}, "sittings": []}
        ckpt.write_json({k: v for k, v in vars(args).items() if not k.startswith("_")}, run_dir / "args.json")
    state["sittings"].append({"started": time.strftime("%Y-%m-%d %H:%M:%S"), "command": command,
                              "pid": os.getpid(), "seconds": 0.0})
    ckpt.write_json(state, state_path)

    def end_sitting(status):
        state["sittings"][-1]["seconds"] = time.time() - T0
        state["sittings"][-1]["status"] = status
        ckpt.write_json(state, state_path)

    def heartbeat():
        # with every checkpoint: a sitting killed later still counts up to its last checkpoint
        state["sittings"][-1]["seconds"] = time.time() - T0
        ckpt.write_json(state, state_path)
    args._heartbeat = heartbeat

    try:
        res = _run_stages(args, command, out, run_dir, state, log, stop, smoke, T0)
    except ckpt.Interrupted as e:
        end_sitting(f"interrupted in {e}")
        log(f"interrupted (signal {stop.signal}); resume with: python3 -m training train --resume {run_dir}")
        raise SystemExit(130)
    except BaseException as e:
        end_sitting(f"failed: {type(e).__name__}: {e}")
        raise
    end_sitting("done")
    return res


def _run_stages(args, command, out, run_dir, state, log, stop, smoke, T0):
    dev = torch.device("cuda" if torch.cuda.is_available() and not args.cpu else "cpu")
    if args.precision == "auto":
        # chosen per sitting: a run resumed on another machine takes what that CPU does natively
        args.precision = "bf16" if vaemod.cpu_has_native_bf16() else "fp32"
    log(f"laser2vec training; out={out} run={run_dir} device={dev} torch={torch.__version__} "
        f"threads={torch.get_num_threads()} smoke={smoke} precision={args.precision} "
        f"channels_last={args.channels_last} widths={args.widths}")
    if dev.type == "cpu" and args.precision == "bf16" and not vaemod.cpu_has_native_bf16():
        log("WARNING: this CPU has neither AVX512-BF16 nor AMX: bf16 autocast is emulated and "
            "several times slower than --precision fp32 (a run resumes with --precision fp32)")
    secs = {}

    # ---------------------------------------------------------------- data
    t = time.time()
    if args.logs:
        from . import logs as logsmod
        limit = args.logs_limit or (load_split(True).get("limit") if smoke else None)
        log(f"training on {len(args.logs)} log(s) given with --logs" + (f", {limit} scans each at most" if limit else "")
            + "; each split in time: first 80 % train, next 10 % validation, last 10 % test")
        logs = logsmod.split_in_time(logsmod.read_logs(args.logs, args.topic, limit, log=log))
    else:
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
    st = state["stages"]
    if st.get("vae", {}).get("done") and (run_dir / "vae.pt").exists():
        vae_info = st["vae"]["info"]
        vae = vaemod.VAE(tuple(vae_info["widths"]))
        vae.load_state_dict(ckpt.load_torch(run_dir / "vae.pt"))
        vae.eval()
        log(f"VAE: done in an earlier sitting ({vae_info['steps']} steps), loaded {run_dir / 'vae.pt'}")
    else:
        vae, vae_info = train_vae(logs["train"], logs["validation"], args, dev, run_dir, log, stop,
                                  heartbeat=args._heartbeat)
        ckpt.save_torch(vae.state_dict(), run_dir / "vae.pt")
        st["vae"] = {"done": True, "info": vae_info}
        ckpt.write_json(state, run_dir / "state.json")
    secs["vae"] = vae_info["seconds"]
    embed_fn = make_embed_fn(vae)

    # ---------------------------------------------------------------- similarity
    t = time.time()
    sim, chosen, results, val_pools, pool_seconds = similarity_stage(logs, vae, args, run_dir, state, log, stop)
    secs["similarity"] = pool_seconds + sum(r["seconds"] for r in results.values())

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
    # the whole VAE (the ONNX keeps only the encoder's mean head): what train --from loads
    ckpt.save_torch({"format": "l2v-weights/1", "vae": vae.state_dict()}, out / "weights.pt")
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
    from . import places
    test_ctx = []
    for lg in logs["test"]:
        ix = places.PlaceIndex(lg)
        test_ctx.append({"index": ix, "bank": ev.embed_np(vae, ev.raster_log(lg, np.arange(len(lg)))).numpy()
                         if ix.ok else None})
    test_pools = {m: simmod.build_pool(logs["test"], m, args.test_triples, args.seed + 30 + k, embed_fn,
                                       ctxs=test_ctx)
                  for k, m in enumerate(simmod.METHODS)}
    cfg = {"recon_scans": args.recon_scans, "retrieval_queries": args.test_queries,
           "rho_queries": args.rho_queries, "mnss_db": args.rho_db, "snms_db": args.rho_db}
    metrics = ev.evaluate_all(vae, sim, logs["test"], test_pools, cfg, args.seed + 40,
                              png_path=out / "reconstructions.png", log=log)
    metrics["encoder_onnx"] = {"bytes": size, **lat, "onnx_vs_torch_max_abs_diff": onnx_err}
    metrics["similarity_selection"] = {"chosen": chosen,
                                       "arms": {a: r["validation"] for a, r in results.items()},
                                       "rule": "score = mean of the MLP's revisit recall@1, recall@10 "
                                               "and self-match rate on the validation building"}
    metrics["vae_validation_loss"] = vae_info["val_loss"]
    secs["evaluation"] = time.time() - t
    log("metrics: " + json.dumps(metrics))

    # ---------------------------------------------------------------- manifest + README
    this_sitting = time.time() - T0
    earlier = [s_ for s_ in state["sittings"][:-1]]
    secs["total"] = this_sitting + sum(float(s_.get("seconds", 0.0)) for s_ in earlier)
    secs["this_sitting"] = this_sitting
    files = {"encoder": {"path": "encoder.onnx", "sha256": ex.sha256_file(enc_path)},
             "similarity": {"path": "similarity.json", "sha256": ex.sha256_file(out / "similarity.json")},
             "reference": {"path": "reference.json", "sha256": ex.sha256_file(out / "reference.json")}}
    mid = ex.model_id(files["encoder"]["sha256"], files["similarity"]["sha256"])
    first_command = state["sittings"][0]["command"]
    manifest = {
        "format_version": 1,
        "model_id": mid,
        "bitmap": {"format": bmp.FORMAT, "size": bmp.SIZE, "range_m": bmp.RANGE_M, "pixel_m": bmp.PIXEL_M},
        "embedding_dim": vaemod.LATENT,
        "files": files,
        "epsilon": eps_info["epsilon"],
        "epsilon_estimation": eps_info,
        "architecture": {"encoder": vaemod.arch(tuple(vae_info["widths"])), "similarity": simmod.ARCH,
                         "encoder_onnx": {"opset": ex.OPSET, "input": "bitmap [N,1,256,256] float32",
                                          "output": "embedding [N,32] float32 (VAE mean head)"}},
        "training": {
            "command": first_command,
            "sittings": [{k: v for k, v in s_.items() if k != "pid"} for s_ in state["sittings"][:-1]] +
                        [{"started": state["sittings"][-1]["started"], "command": command,
                          "seconds": this_sitting, "status": "done"}],
            "data": [{"log": l.name, "file": f"{Path(l.path).parent.name}/{Path(l.path).name}",
                      "building": l.building, "scans": len(l), "beams": l.n_beams,
                      "angle_min": l.angle_min, "angle_increment": l.angle_increment,
                      "range_max": l.range_max, "time": l.time_source, "split": s}
                     for s, ls in logs.items() for l in ls],
            "data_dir": "${L2V_DATA_DIR:-<repo>/../shared/data}" if not args.logs else None,
            "logs": None if not args.logs else {
                "files": list(args.logs), "topics": args.topic or None,
                "split": "each log in time: first 80 % train, next 10 % validation, last 10 % test",
                "pose_pairs": {l.name: places.pose_ground_truth(l) for l in logs["train"]},
                "pose_source": {l.name: getattr(l, "pose_source", None) for l in logs["train"]}},
            "fine_tuned_from": getattr(args, "_init", (None, None, None))[2],
            "weights": {"path": "weights.pt", "sha256": ex.sha256_file(out / "weights.pt"),
                        "what": "PyTorch state dict of the whole VAE (encoder and decoder), for train --from"},
            "split": {"train": [l.building for l in logs["train"]],
                      "validation": [l.building for l in logs["validation"]],
                      "test": [l.building for l in logs["test"]],
                      "scans": counts, "file": "training/split.json" if not args.logs else None},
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
            "augmentation": "per pair: one rotation U(-pi,pi) p=.5 and mirror p=.5 (the hard negative "
                            "gets its anchor's); beam window 15-100% p=.15; subset pairs: window "
                            "5-50% log-uniform + range noise U(0,0.1) m, positive turned U(-30,30) deg p=.5",
            "metric": {"weight": args.metric_weight, "tau": args.metric_tau, "floor": args.metric_floor,
                       "loss": "InfoNCE on -||mu_a - mu_b||^2 / (tau * max(batch mean squared distance, floor)); positives within "
                               "1.5 m and 45 deg (revisit p=.7 when there is one) or subset pairs "
                               f"(p={args.p_subset}); 3/8 of the batch pairs, 1/4 hard negatives (> 8 m, "
                               "among the 10 nearest in the memory bank)",
                       "log_weight_power": args.log_weight_power},
            "similarity": {"batch": 256, "margin": 0.01, "optimizer": "Adam 1e-3",
                           "bce_weight": args.sim_bce_weight,
                           "targets": {"identical": simmod.IDENTICAL, "same_place": simmod.SAME,
                                       "different": simmod.DIFFERENT},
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
    from . import places
    p.add_argument("--out", default=None, help="bundle directory (default for --smoke: a temp dir)")
    p.add_argument("--run-dir", default=None, help="checkpoints/log (default training/runs/<time>)")
    p.add_argument("--smoke", action="store_true", help="a few steps on a handful of real scans")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--logs", nargs="+", default=None, metavar="FILE",
                   help="train on these logs (any format l2v reads: CARMEN, full-rate, ROS 1/2 bags, ...) "
                        "instead of the shared split; each is split in time 80/10/10 into train/validation/test")
    p.add_argument("--topic", action="append", default=None, help="with --logs: the laser topic(s) to read")
    p.add_argument("--logs-limit", type=int, default=0, help="with --logs: at most this many scans a log")
    p.add_argument("--from", dest="from_bundle", default=None, metavar="DIR",
                   help="fine-tune the VAE of this bundle (its weights.pt, else encoder.onnx's weights), or "
                        "of a run snapshot whose VAE stage was done (training/checkpoints/NAME), instead of starting from random weights; the similarity MLP is trained anew")
    p.add_argument("--from-freeze", type=float, default=0.2,
                   help="with --from a bundle without weights.pt: the encoder stays frozen for this "
                        "fraction of the VAE budget while the (untrained) decoder learns")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue an interrupted run from its last checkpoint (its args.json; options "
                        "given here override it, e.g. a longer --vae-minutes)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--cpu", action="store_true", help="ignore CUDA")
    p.add_argument("--vae-minutes", type=float, default=30.0)
    p.add_argument("--vae-max-steps", type=int, default=0)
    p.add_argument("--vae-clock", choices=["wall", "cpu"], default="wall",
                   help="what --vae-minutes (and its LR / KL schedule) counts: wall time, or the "
                        "process's CPU time (time a niced or SIGSTOPped run does not get is not spent)")
    p.add_argument("--vae-batch", type=int, default=128)
    p.add_argument("--widths", default="16/32/64/64", help="conv widths of the VAE (decoder mirrors them)")
    p.add_argument("--precision", choices=["auto", "bf16", "fp32"], default="auto",
                   help="VAE training forward/backward under bf16 autocast on CPU (export stays fp32); "
                        "auto: bf16 where the CPU has AVX512-BF16 or AMX, else fp32 (emulated bf16 is ~5x slower)")
    p.add_argument("--no-channels-last", dest="channels_last", action="store_false",
                   help="keep NCHW (channels_last is faster with bf16 on CPU)")
    p.add_argument("--metric-weight", type=float, default=50.0,
                   help="weight of the InfoNCE pair loss on the VAE mean (0: the paper's VAE only)")
    p.add_argument("--mean-sphere", type=float, default=None, metavar="R",
                   help="put the VAE mean on the sphere of radius R (L2 ranks as cosine; the pair "
                        "loss's logits are cos/tau); 0: the raw mean; default: --from's bundle's, else 0")
    p.add_argument("--recon-weight", type=float, default=1.0,
                   help="weight of the VAE loss (reconstruction + KL) against the pair loss")
    p.add_argument("--metric-tau", type=float, default=0.1,
                   help="temperature of the pair loss, relative to the batch's mean squared distance")
    p.add_argument("--metric-floor", type=float, default=8.0,
                   help="the temperature's scale is at least this mean squared distance (keeps the "
                        "posterior from collapsing into a tiny embedding space)")
    p.add_argument("--p-subset", type=float, default=0.2, help="fraction of subset (beam window) pairs")
    p.add_argument("--p-inject", type=float, default=0.0,
                   help="fraction of injection pairs (Table III: a 10-91 deg window of a scan against "
                        "another scan with it injected; that scan without it is the hard negative)")
    p.add_argument("--p-moved", type=float, default=0.0,
                   help="fraction of moved-viewpoint pairs (places.moved: the scan re-projected from a "
                        "pose up to 1.5 m away, turned by up to 45 deg, as its positive)")
    p.add_argument("--val-table3", action="store_true",
                   help="also measure a Table III-like precision (L2, partial.table3_precision) on the "
                        "validation building at the start and at every validation; select on the mean "
                        "of recall@10 and its identical / noised means")
    p.add_argument("--pos-radius", type=float, default=places.RADIUS_M,
                   help="train positives (revisits, nearby scans) are within this many metres "
                        "(validation and evaluation keep 1.5 m)")
    p.add_argument("--pos-heading", type=float, default=places.HEADING_DEG,
                   help="and facing within this many degrees (validation keeps 45)")
    p.add_argument("--p-revisit", type=float, default=0.7,
                   help="probability of a revisit positive (else a nearby scan) when one exists")
    p.add_argument("--log-weight-power", type=float, default=0.5,
                   help="a train log is drawn with probability ~ scans^power (intel is 2/3 of the scans)")
    p.add_argument("--no-hard-bank", dest="p_hard_bank", action="store_false",
                   help="hard negatives are random far scans (no memory bank)")
    p.add_argument("--bank-minutes", type=float, default=10.0, help="memory bank refresh interval")
    p.add_argument("--val-minutes", type=float, default=10.0,
                   help="validation revisit recall (L2) every this many minutes (model selection)")
    p.add_argument("--checkpoint-minutes", type=float, default=5.0)
    p.add_argument("--vae-lr", type=float, default=1e-3)
    p.add_argument("--vae-val-scans", type=int, default=512)
    p.add_argument("--kl-warmup", type=float, default=0.25,
                   help="KL weight rises linearly 0 -> 1 over this fraction of the VAE budget")
    p.add_argument("--sim-minutes", type=float, default=15.0)
    p.add_argument("--sim-arms", default="paper,v2", help="similarity MLPs to train and compare")
    p.add_argument("--sim-bce-weight", type=float, default=1.0, help="calibration loss weight (v2 arm)")
    p.add_argument("--sim-arm-minutes", type=float, default=4.0,
                   help="training time of each similarity arm at least (whatever the pools took)")
    p.add_argument("--triples", type=int, default=10000, help="training triples per method")
    p.add_argument("--val-triples", type=int, default=1000)
    p.add_argument("--test-triples", type=int, default=1000)
    p.add_argument("--val-queries", type=int, default=500)
    p.add_argument("--test-queries", type=int, default=300)
    p.add_argument("--recon-scans", type=int, default=1000)
    p.add_argument("--rho-queries", type=int, default=10)
    p.add_argument("--rho-db", type=int, default=400)
    p.add_argument("--eps-scans", type=int, default=128)
    p.add_argument("--eps-dirs", type=int, default=2)
    p.add_argument("--log-every", type=int, default=20)


SMOKE_OVERRIDES = dict(vae_minutes=1.0, vae_max_steps=3, vae_batch=8, vae_val_scans=16, val_minutes=0.0,
                       sim_minutes=0.1, triples=48, val_triples=32, test_triples=32,
                       val_queries=5, test_queries=5, recon_scans=16, rho_queries=2,
                       rho_db=210, eps_scans=8, eps_dirs=1, log_every=1)


def apply_smoke(args, argv):
    if args.smoke:
        given = given_dests(argv)
        for k, v in SMOKE_OVERRIDES.items():
            if k not in given:
                setattr(args, k, v)
    return args
