"""A new similarity head on a bundle's frozen embeddings (model v3, issue 11):

    python3 -m training head --from models/ --run-dir /work/runs/v4-head \\
        --out /work/runs/v4-head/bundle --threads 1 [--evaluate]

The encoder is the bundle's encoder.onnx, unchanged: every scan of the train and validation
buildings (training/split.json) is embedded with it once, as the extension would.  The head
is the monotone MLP of ``similarity.project_monotone`` (self-best guaranteed), trained with

* a listwise retrieval loss (``similarity.multi_positive_nce``): a query scan that has a
  revisit (within 1.5 m, facing within 45 deg, > 30 s apart) against up to ``--positives``
  of its revisits, ``--hard`` hard negatives (among the 64 nearest in L2 of the scans more
  than 3 m away) and ``--random`` random scans more than 3 m away;
* the same loss on partial-scan and (lightly noised) identical pairs of the run's triple
  pools (``pools.pt``: a Table III-sized beam window with range noise / <= 3 cm noise against
  its whole scan, the other triples' scans in the batch as negatives);
* a BCE calibration term on pairs with an absolute target (``similarity.IDENTICAL``, SAME,
  DIFFERENT: revisits, partial scans, identical pairs, scans > 8 m away).

Each variant (``--variants H1:BCE_WEIGHT,...``, hidden sizes multiples of 64) is trained for
``--minutes`` and the step with the best heading-aware revisit recall@10 on the VALIDATION
building is kept; the best variant is shipped.  Its logit is then calibrated on validation
pairs (``similarity.fit_logit_calibration``, folded into layer 3).  The bundle is the old
one with the new similarity.json (and reference.json, manifest.json, README.md).
"""
from __future__ import annotations

import copy
import json
import math
import shlex
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from . import checkpoint as ckpt
from . import data as datamod
from . import evaluate as ev
from . import export as ex
from . import places
from . import similarity as simmod

NEG_M = 3.0          # candidates closer than this to the query are neither positive nor negative
HARD_POOL = 64       # hard negatives are drawn from this many L2 nearest far scans


def add_args(p):
    p.add_argument("--from", dest="from_bundle", default="models", help="bundle whose encoder is kept")
    p.add_argument("--vae", default=None, help="the bundle's VAE state dict (vae.pt of its run): --evaluate "
                                                "embeds with it instead of encoder.onnx")
    p.add_argument("--run-dir", default="training/runs/v3-head")
    p.add_argument("--out", default=None, help="bundle directory to write (default RUN_DIR/bundle)")
    p.add_argument("--pools", default=None, help="triple pools of the bundle's run (default RUN_DIR/pools.pt)")
    p.add_argument("--variants", default="256:0.1,256:0,128:0.1", help="H1:BCE_WEIGHT,... to compare")
    p.add_argument("--minutes", type=float, default=3.0, help="training time per variant")
    p.add_argument("--steps", type=int, default=0,
                   help="at most this many steps per variant (0: --minutes alone); with --val-steps, a "
                        "budget that does not depend on the machine's load")
    p.add_argument("--val-steps", type=int, default=0,
                   help="validate every this many steps (0: every --val-every seconds)")
    p.add_argument("--queries", type=int, default=48, help="revisit queries per batch")
    p.add_argument("--pairs", type=int, default=48, help="partial-scan and identical pairs per batch (each)")
    p.add_argument("--pair-weight", type=float, default=1.0,
                   help="weight of the partial-scan / identical listwise terms (revisits: 1)")
    p.add_argument("--positives", type=int, default=4)
    p.add_argument("--hard", type=int, default=48)
    p.add_argument("--random", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--init", choices=["l2", "distance", "bundle"], default="l2",
                   help="start: similarity.init_l2_like (unpaired units with thresholds), v2's "
                        "init_distance_like (pairs over random directions) or the --from bundle's head "
                        "(with --first-layer query: similarity.mirrored_head, twice its width)")
    p.add_argument("--first-layer", choices=["difference", "query"], default="difference",
                   help="difference: units of q - v only (v3); query: units that also see q "
                        "(similarity.project_query_gated: still self-best and monotone for the cascade)")
    p.add_argument("--partial-weight", type=float, default=0.0,
                   help="weight of the partial-scan term (partial.partial_pairs: Table III-sized windows "
                        "injected into other train scans, identical / noised)")
    p.add_argument("--partial-pairs", type=int, default=6000, help="partial-scan pairs to embed (cached)")
    p.add_argument("--partial-batch", type=int, default=48)
    p.add_argument("--table3", action="store_true",
                   help="also measure a Table III-like partial-scan precision on the validation "
                        "building at every validation (partial.table3_precision)")
    p.add_argument("--recall-floor", default=None, metavar="R1,R10",
                   help="with --table3: keep the step with the best Table III mean among those whose "
                        "validation recall@1 / @10 are at least these")
    p.add_argument("--tolerance", type=float, default=0.01,
                   help="ship the smallest variant within this validation recall@10 of the best")
    p.add_argument("--val-queries", type=int, default=300)
    p.add_argument("--val-every", type=float, default=30.0, help="seconds between validations")
    p.add_argument("--calibration-queries", type=int, default=300)
    p.add_argument("--self-min", type=float, default=0.96, help="median s(q, q) on validation at least")
    p.add_argument("--far-max", type=float, default=0.04, help="median s for pairs > 10 m on validation at most")
    p.add_argument("--evaluate", action="store_true", help="recompute the manifest's test metrics (needs --vae)")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--smoke", action="store_true", help="a few scans and seconds (tests)")


def parse_variants(spec: str):
    out = []
    for part in spec.split(","):
        h1, w = part.split(":")
        h1, w = int(h1), float(w)
        if h1 <= 0 or h1 % 64 or w < 0:
            raise ValueError(f"variant {part!r}: H1 must be a positive multiple of 64 (the fast "
                             f"kernel's tile), the BCE weight >= 0")
        out.append((h1, w))
    return out


def choose_variant(results, tolerance: float) -> int:
    """The cheapest variant (smallest h1, then the better) whose validation recall@10 is
    within ``tolerance`` of the best one's: search cost grows with h1 (issue 11, item 5)."""
    top = max(r["best"]["recall@10"] for r in results)
    ok = [j for j, r in enumerate(results) if r["best"]["recall@10"] >= top - tolerance]
    return min(ok, key=lambda j: (results[j]["h1"], -results[j]["best"]["recall@10"], -results[j]["best"]["recall@1"]))


def embed_log(enc, lg, batch: int = 256) -> torch.Tensor:
    """The embeddings (``enc``: an export.OnnxEncoder) of every scan of a log (the contract
    bitmaps), rasterised a batch at a time."""
    parts = [enc.embed(ev.raster_log(lg, np.arange(s, min(len(lg), s + batch))))
             for s in range(0, len(lg), batch)]
    return torch.cat(parts) if parts else torch.zeros(0, 32)


class LogData:
    """One train log: its embeddings, pose neighbours, the scans with a revisit and, for
    each of them, the HARD_POOL nearest (L2) scans more than NEG_M away."""

    def __init__(self, lg, emb: torch.Tensor, chunk: int = 1024):
        self.log, self.emb = lg, emb
        self.ix = places.PlaceIndex(lg)
        self.queries = np.flatnonzero(self.ix.has_revisit) if self.ix.ok else np.zeros(0, np.int64)
        xy = torch.from_numpy(self.ix.xy)
        hard = []
        for s in range(0, len(self.queries), chunk):
            q = torch.from_numpy(self.queries[s:s + chunk])
            d = torch.cdist(emb[q], emb)
            d[torch.cdist(xy[q], xy) <= NEG_M] = float("inf")
            hard.append(torch.topk(d, min(HARD_POOL, d.shape[1]), largest=False).indices)
        self.hard = torch.cat(hard) if hard else torch.zeros(0, HARD_POOL, dtype=torch.int64)


def sample_batch(rng, datas, p, args):
    """q [B, 32], candidates [B, C, 32], positive / valid masks [B, C] and BCE targets [B, C]
    (NaN: none) for B revisit queries."""
    P, Hn, Rn = args.positives, args.hard, args.random
    C = P + Hn + Rn
    B = args.queries
    qs, cs = [], []
    pos = np.zeros((B, C), bool)
    valid = np.zeros((B, C), bool)
    tgt = np.full((B, C), np.nan, np.float32)
    for b in range(B):
        k = int(rng.choice(len(datas), p=p))
        d = datas[k]
        t = int(rng.integers(len(d.queries)))
        i = int(d.queries[t])
        rv = d.ix.revisits(i)
        pp = rng.choice(rv, size=min(P, rv.size), replace=False)
        hh = d.hard[t][torch.from_numpy(rng.integers(0, d.hard.shape[1], Hn))].numpy()
        dist = d.ix.distances(i)
        far = np.flatnonzero(dist > NEG_M)
        rr = far[rng.integers(0, far.size, Rn)] if far.size else np.full(Rn, i)
        idx = np.concatenate([pp, np.full(P - pp.size, i), hh, rr]).astype(np.int64)
        valid[b] = True
        valid[b, pp.size:P] = False
        pos[b, :pp.size] = True
        tgt[b, :pp.size] = simmod.SAME
        tgt[b, P:][dist[idx[P:]] > places.FAR_M] = simmod.DIFFERENT
        if not far.size:
            valid[b, P + Hn:] = False
        qs.append(d.emb[i])
        cs.append(d.emb[torch.from_numpy(idx)])
    f = torch.from_numpy
    return torch.stack(qs), torch.stack(cs), f(pos), f(valid), f(tgt)


def in_batch_pairs(rng, pool, n):
    """q [n, 32], candidates [n, n + 1, 32] (every sampled whole scan, then the triple's B),
    positive = the diagonal, and the targets (la on the diagonal)."""
    idx = torch.from_numpy(rng.integers(0, pool["q"].shape[0], n))
    q, a, b = pool["q"][idx], pool["a"][idx], pool["b"][idx]
    cands = torch.cat([a[None].expand(n, n, -1), b[:, None]], 1)
    pos = torch.zeros(n, n + 1, dtype=torch.bool)
    pos[torch.arange(n), torch.arange(n)] = True
    tgt = torch.full((n, n + 1), float("nan"))
    tgt[torch.arange(n), torch.arange(n)] = pool["la"][idx]
    tgt[:, n] = pool["lb"][idx]
    return q, cands, pos, torch.ones_like(pos), tgt


def _logits(model, q, cands):
    B, C, D = cands.shape
    return model.logit(q[:, None].expand(B, C, D).reshape(-1, D), cands.reshape(-1, D)).view(B, C)


def _bce(z, tgt):
    m = ~torch.isnan(tgt)
    if not bool(m.any()):
        return z.sum() * 0.0
    return torch.nn.functional.binary_cross_entropy_with_logits(z[m], tgt[m])


def validation_recall(model, lg, emb, qidx) -> dict:
    model.eval()
    r = ev.revisit_recall(lg, ev.mlp_scorer(model, emb), qidx)
    return {"recall@1": r["recall@1"], "recall@10": r["recall@10"]}


def _new_head(datas, h1, args):
    """The start of a variant and its projection (called after every step)."""
    query = args.first_layer == "query"
    if args.init == "bundle":
        start = copy.deepcopy(args._bundle_head)
        model, partner = simmod.mirrored_head(start) if query else (start, None)
        if model.l1.out_features != h1:
            raise SystemExit(f"--init bundle: variant h1 {h1} but the bundle's head gives {model.l1.out_features}")
        init = {"from": "bundle", "h1": model.l1.out_features}
    else:
        model = simmod.SimilarityMLP(h1=h1)
        allv = torch.cat([d.emb for d in datas])
        paired = args.init == "distance"
        if query and paired:
            raise SystemExit("--first-layer query starts from --init l2 or bundle")
        init_fn = simmod.init_distance_like if paired else simmod.init_l2_like
        init = init_fn(model, {"q": allv, "a": allv, "b": allv}, args.seed)
        partner = simmod.l2_like_partners(h1, model.l1.in_features // 2) if query else None
    if query:
        project = lambda: simmod.project_query_gated(model, partner)
    else:
        project = lambda: simmod.project_monotone(model, paired=args.init == "distance")
    project()
    return model, project, init


def _validate(model, val, args):
    lg, emb, qidx = val[:3]
    r = validation_recall(model, lg, emb, qidx)
    if len(val) > 3 and val[3] is not None:
        from . import partial as partialmod
        t3 = partialmod.table3_precision(partialmod.mlp_score(model), emb, val[3])
        r.update({"table3_identical": t3["mean"]["identical"], "table3_noised": t3["mean"]["noised"]})
    return r


def _selection_key(r, args):
    if "table3_identical" in r and args.recall_floor:
        f1, f10 = (float(v) for v in args.recall_floor.split(","))
        ok = r["recall@1"] >= f1 and r["recall@10"] >= f10
        return (ok, r["table3_identical"] + r["table3_noised"], r["recall@10"], r["recall@1"])
    return (r["recall@10"], r["recall@1"])


def train_head(datas, pools, h1, bce_weight, seconds, args, val, log=print, partial=None):
    """One variant: monotone start, Adam, projection after every step; the state with the best
    validation recall@10 (then @1) is returned (with --table3 --recall-floor: the best Table III
    mean among the states within the recall floors)."""
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    model, project, init = _new_head(datas, h1, args)
    opt = torch.optim.Adam(model.parameters(), lr=args.lr)
    w = np.array([len(d.queries) for d in datas], np.float64) ** 0.5
    p = w / w.sum()
    best = {"step": 0, **_validate(model, val, args)}
    best_state = copy.deepcopy(model.state_dict())
    log(f"  variant h1={h1} bce={bce_weight}: start ({args.init}-like, first layer {args.first_layer}) validation {best}")
    t0 = last = time.time()
    step = 0
    hist = []
    max_steps = args.steps or math.inf
    while time.time() - t0 < seconds and step < max_steps:
        model.train()
        q, c, pos, valid, tgt = sample_batch(rng, datas, p, args)
        z = _logits(model, q, c)
        loss = simmod.multi_positive_nce(z, pos, valid)
        bce = _bce(z, tgt)
        for name in ("subset", "identical"):
            if pools.get(name) is None:
                continue
            q2, c2, pos2, valid2, tgt2 = in_batch_pairs(rng, pools[name], args.pairs)
            z2 = _logits(model, q2, c2)
            loss = loss + args.pair_weight * simmod.multi_positive_nce(z2, pos2, valid2)
            bce = bce + _bce(z2, tgt2)
        if partial is not None and args.partial_weight > 0:
            from . import partial as partialmod
            q3, c3, pos3, valid3 = partialmod.in_batch(rng, partial, args.partial_batch)
            loss = loss + args.partial_weight * simmod.multi_positive_nce(_logits(model, q3, c3), pos3, valid3)
        total = loss + bce_weight * bce
        opt.zero_grad()
        total.backward()
        opt.step()
        project()
        step += 1
        due = step % args.val_steps == 0 if args.val_steps else time.time() - last > args.val_every
        if due or time.time() - t0 >= seconds or step >= max_steps:
            r = _validate(model, val, args)
            hist.append({"step": step, "seconds": time.time() - t0, "loss": float(loss.detach()), "bce": float(bce.detach()), **r})
            t3 = f" table III {r['table3_identical']:.3f} / {r['table3_noised']:.3f}" if "table3_identical" in r else ""
            log(f"  step {step} loss {hist[-1]['loss']:.3f} bce {hist[-1]['bce']:.3f} validation recall@1 "
                f"{r['recall@1']:.3f} @10 {r['recall@10']:.3f}{t3}")
            if _selection_key(r, args) > _selection_key(best, args):
                best = {"step": step, **r}
                best_state = copy.deepcopy(model.state_dict())
            last = time.time()
    model.load_state_dict(best_state)
    model.eval()
    return model, {"h1": h1, "bce_weight": bce_weight, "init": args.init, "first_layer": args.first_layer,
                   "partial_weight": args.partial_weight, "steps": step, "seconds": time.time() - t0,
                   "best": best, "history": hist, "distance_init": init}


@torch.no_grad()
def calibration_data(model, lg, emb, queries, seed):
    """Validation pairs for the logit calibration: random queries against every other scan
    of the log; y = same place (within 1.5 m and facing within 45 deg, any time apart, as
    in `l2v eval`'s reliability curve); the median logits of s(q, q) and of the per-query
    median over scans > 10 m apart (the medians `l2v eval` reports)."""
    rng = np.random.default_rng(seed)
    N = len(lg)
    P = lg.poses
    zs, ys, zself, zfar = [], [], [], []
    for i in rng.choice(N, size=min(queries, N), replace=False):
        z = model.logit(emb[i][None].expand(N, -1), emb).numpy()
        d = np.hypot(P[:, 0] - P[i, 0], P[:, 1] - P[i, 1])
        dh = np.abs(places.wrap(P[:, 2] - P[i, 2]))
        y = (d < ev.REVISIT_M) & (dh < np.radians(ev.REVISIT_DEG))
        keep = np.arange(N) != i
        zs.append(z[keep]); ys.append(y[keep])
        zself.append(float(z[i]))
        if (d > 10).any():
            zfar.append(float(np.median(z[d > 10])))
    return np.concatenate(zs), np.concatenate(ys).astype(np.float64), float(np.median(zself)), float(np.median(zfar))


def write_bundle(src: Path, out: Path, model, info: dict, evaluate_fn=None, log=print) -> dict:
    """``src`` with the new head: similarity.json, reference.json (pair similarities of the
    same reference scans), manifest.json (new sha256s and model_id, the head's training),
    README.md."""
    from . import report
    out.mkdir(parents=True, exist_ok=True)
    for f in ("encoder.onnx", "reconstructions.png"):
        if (src / f).exists() and src.resolve() != out.resolve():
            shutil.copyfile(src / f, out / f)
    simmod.save_json(model, out / "similarity.json")
    sim = simmod.from_json(json.loads((out / "similarity.json").read_text())).eval()
    ref = json.loads((src / "reference.json").read_text())
    e = torch.tensor([s["embedding"] for s in ref["scans"]], dtype=torch.float32)
    with torch.no_grad():
        for pr in ref["pairs"]:
            pr["similarity"] = float(sim(e[pr["a"]][None], e[pr["b"]][None])[0])
    ex.write_json(ref, out / "reference.json")
    man = json.loads((src / "manifest.json").read_text())
    man["files"]["similarity"]["sha256"] = ex.sha256_file(out / "similarity.json")
    man["files"]["reference"]["sha256"] = ex.sha256_file(out / "reference.json")
    previous = man["model_id"]
    man["model_id"] = ex.model_id(man["files"]["encoder"]["sha256"], man["files"]["similarity"]["sha256"])
    man["architecture"]["similarity"] = simmod.arch(model.l1.out_features, model.l2.out_features)
    man["training"]["similarity_head"] = {**info, "encoder_of": previous}
    if evaluate_fn is not None:
        man["metrics"].update(evaluate_fn(sim))
    ex.write_json(man, out / "manifest.json")
    report.write_readme(out / "README.md", man)
    ex.verify_bundle(out)
    log(f"bundle written to {out}: model_id {man['model_id']} (encoder of {previous})")
    return man


def run(args, argv):
    T0 = time.time()
    torch.set_num_threads(args.threads)
    from .train import Logger, load_split
    run_dir = Path(args.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    out = Path(args.out) if args.out else run_dir / "bundle"
    log = Logger(run_dir / "head-log.txt")
    command = "python3 -m training " + " ".join(shlex.quote(a) for a in argv)
    log(f"command: {command}")
    src = Path(args.from_bundle)
    ex.verify_bundle(src)
    variants = parse_variants(args.variants)
    split = load_split(args.smoke)
    limit = split.get("limit")
    enc = ex.OnnxEncoder(src / "encoder.onnx", args.threads)
    t = time.time()
    train_logs = datamod.load_logs(split["train"], limit)
    val_logs = datamod.load_logs(split["validation"], limit)
    cache = run_dir / "embeddings.pt"
    key = {"model_id": json.loads((src / "manifest.json").read_text())["model_id"], "smoke": args.smoke}
    saved = ckpt.load_torch(cache) if cache.exists() else None
    if saved is not None and saved.get("key") == key:
        embs = saved["embs"]
        log(f"embeddings loaded from {cache}")
    else:
        embs = {lg.name: embed_log(enc, lg) for lg in train_logs + val_logs}
        ckpt.save_torch({"key": key, "embs": embs}, cache)
    log(f"data and embeddings: {sum(len(l) for l in train_logs)} train, {sum(len(l) for l in val_logs)} "
        f"validation scans in {time.time() - t:.0f}s")
    datas = [LogData(lg, embs[lg.name]) for lg in train_logs]
    datas = [d for d in datas if len(d.queries)]
    for d in datas:
        log(f"  {d.log.name}: {len(d.log)} scans, {len(d.queries)} with a revisit")
    if not datas:
        raise SystemExit("no train log has pose ground truth with revisits: nothing to train the head on")
    pools_path = Path(args.pools) if args.pools else run_dir / "pools.pt"
    pools = ckpt.load_torch(pools_path)["train"] if pools_path.exists() else {}
    log(f"partial-scan / identical pairs: " + ", ".join(
        f"{m}={0 if pools.get(m) is None else len(pools[m]['y'])}" for m in ("subset", "identical"))
        + f" from {pools_path}" if pools else f"no pools at {pools_path}: revisit pairs only")
    vlg = val_logs[0]
    vemb = embs[vlg.name]
    vq = ev.revisit_queries(vlg, args.val_queries, args.seed + 3)
    l2 = ev.revisit_recall(vlg, ev.l2_scorer(vemb), vq)
    log(f"validation {vlg.name}: {len(vq)} revisit queries; embedding_l2 recall@1 {l2['recall@1']:.3f} "
        f"@10 {l2['recall@10']:.3f}")
    if args.init == "bundle":
        args._bundle_head = simmod.from_json(json.loads((src / "similarity.json").read_text()))
    tset = partial = None
    if args.table3 or args.partial_weight > 0:
        from . import partial as partialmod
        tkey = {**key, "what": "table3", "seed": args.seed}
        tpath = run_dir / "table3.pt"
        saved = ckpt.load_torch(tpath) if tpath.exists() else None
        if saved is not None and saved.get("key") == tkey:
            full = saved["set"]
        else:
            full = partialmod.table3_set(enc, vlg, partialmod.load_templates(datamod.data_dir()),
                                         injected=20 if args.smoke else 500, seed=args.seed + 9, log=log)
            ckpt.save_torch({"key": tkey, "set": full}, tpath)
        t3 = partialmod.table3_precision(partialmod.l2_score, vemb, full)
        log(f"validation {vlg.name}: table III-like precision@{t3['k']} of embedding_l2: "
            f"identical {t3['mean']['identical']:.3f}, noised {t3['mean']['noised']:.3f}")
        tset = full if args.table3 else None
    if args.partial_weight > 0:
        pkey = {**key, "what": "partial", "n": args.partial_pairs, "seed": args.seed}
        ppath = run_dir / "partial_pairs.pt"
        saved = ckpt.load_torch(ppath) if ppath.exists() else None
        if saved is not None and saved.get("key") == pkey:
            partial = saved["pairs"]
        else:
            partial = partialmod.partial_pairs(enc, train_logs, embs, args.partial_pairs, args.seed + 11, log=log)
            ckpt.save_torch({"key": pkey, "pairs": partial}, ppath)
    seconds = 2.0 if args.smoke else args.minutes * 60.0
    results, models = [], []
    for h1, w in variants:
        m, info = train_head(datas, pools, h1, w, seconds, args, (vlg, vemb, vq, tset), log, partial=partial)
        results.append(info)
        models.append(m)
        log(f"variant h1={h1} bce={w}: best validation {info['best']}")
    k = choose_variant(results, args.tolerance)
    model = models[k]
    log(f"shipping variant h1={results[k]['h1']} bce={results[k]['bce_weight']}")
    z, y, zs, zf = calibration_data(model, vlg, vemb, args.calibration_queries, args.seed + 5)
    a, c, cal = simmod.fit_logit_calibration(z, y, zs, zf, args.self_min, args.far_max)
    simmod.fold_logit_calibration(model, a, c)
    s = 1 / (1 + np.exp(-(a * z + c)))
    cal.update({"a": a, "c": c, "reliability": simmod.reliability(s, y)})
    log(f"logit calibration on {vlg.name}: a {a:.4f} c {c:.4f}; median s(q,q) {cal['self']:.3f}, "
        f"median > 10 m {cal['far']:.3f}; reliability {cal['reliability']}")
    final = _validate(model, (vlg, vemb, vq, tset), args)
    final.update({k: v for k, v in ev.self_match(vlg, ev.mlp_scorer(model, vemb), args.val_queries, args.seed + 4).items()})
    log(f"final validation {vlg.name}: " + json.dumps(final))
    info = {"command": command, "seconds": time.time() - T0, "variants": results, "chosen": k,
            "rule": f"smallest h1 within {args.tolerance} validation recall@10 of the best",
            "validation": {"log": vlg.name, "embedding_l2": {"recall@1": l2["recall@1"], "recall@10": l2["recall@10"]},
                           "laser2vec": final, "queries": len(vq)},
            "calibration": cal,
            "loss": "multi-positive InfoNCE on logits (revisits vs hard/random scans > 3 m; partial-scan and "
                    "identical pairs vs in-batch scans) + bce_weight * BCE on pairs with a target",
            "batch": {"queries": args.queries, "pairs": args.pairs, "pair_weight": args.pair_weight, "positives": args.positives,
                      "hard": args.hard, "random": args.random}, "lr": args.lr, "seed": args.seed}
    evaluate_fn = None
    if args.evaluate:
        evaluate_fn = _test_metrics(args, split, limit, enc, log)
    return write_bundle(src, out, model, info, evaluate_fn, log)


def _test_metrics(args, split, limit, enc, log):
    """The manifest's test metrics (train.run_train's evaluation stage) for the new head,
    embedded by the bundle's encoder.onnx ``enc`` (the same embeddings as its VAE's mean
    head, within the export's 1e-5), or by the VAE of ``--vae``, which also re-measures
    the reconstructions (otherwise the bundle's reconstruction numbers stay)."""
    from .train import make_embed_fn
    if args.vae:
        from .vae import VAE, widths_of
        sd = torch.load(args.vae, map_location="cpu")
        vae = VAE(widths_of(sd))
        vae.load_state_dict(sd)
        vae.eval()
    else:
        vae = enc
    test_logs = datamod.load_logs(split["test"], limit)

    def f(sim):
        t = time.time()
        embed_fn = make_embed_fn(vae)
        ctx = []
        for lg in test_logs:
            ix = places.PlaceIndex(lg)
            ctx.append({"index": ix, "bank": ev.embed_np(vae, ev.raster_log(lg, np.arange(len(lg)))).numpy()
                        if ix.ok else None})
        n = 32 if args.smoke else 1000
        pools = {m: simmod.build_pool(test_logs, m, n, args.seed + 30 + k, embed_fn, ctxs=ctx)
                 for k, m in enumerate(simmod.METHODS)}
        cfg = {"recon_scans": 16 if args.vae else 0,  # the encoder is unchanged: its reconstruction numbers stay
               "retrieval_queries": 5 if args.smoke else 300,
               "rho_queries": 2 if args.smoke else 10, "mnss_db": 210 if args.smoke else 400,
               "snms_db": 210 if args.smoke else 400}
        m = ev.evaluate_all(vae, sim, test_logs, pools, cfg, args.seed + 40, png_path=None, log=log)
        log(f"test metrics in {time.time() - t:.0f}s")
        return {k: v for k, v in m.items() if k != "reconstruction"}
    return f
