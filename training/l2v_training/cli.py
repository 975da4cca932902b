"""Command line: ``python3 -m training {train,bitmaps,verify}`` (run from the repo root)."""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def cmd_bitmaps(args):
    from . import bitmap as bmp
    from . import data as datamod
    lg = datamod.read_log(args.log, args.limit)
    out = open(args.out, "w") if args.out and args.out != "-" else sys.stdout
    first = last = None
    if args.window:
        first, last = args.window
    for i in range(len(lg)):
        r = lg.ranges[i]
        f = first
        l = last
        if f is not None:
            l = min(l, len(r) - 1)
        bm = bmp.rasterize(r, lg.angle_min, lg.angle_increment, lg.range_max, f, l)
        rec = {"index": i, "ranges": [float(str(np.float32(v))) for v in r],
               "angle_min": lg.angle_min, "angle_increment": lg.angle_increment,
               "range_max": lg.range_max, "sha256": bmp.bitmap_sha256(bm)}
        if f is not None:
            rec["first_beam"], rec["last_beam"] = f, l
        if args.pose:
            rec["pose"] = [float(v) for v in lg.poses[i]]
            rec["timestamp"] = float(lg.times[i]) if lg.time_valid else None
        out.write(json.dumps(rec, allow_nan=False) + "\n")
    if out is not sys.stdout:
        out.close()


def cmd_reference(args):
    """Rewrites reference.json of a trained bundle from its run's checkpoint (the same
    `pick_reference` the training run calls), and its sha256 in the manifest. For bundles
    trained before the reference scans used float32 angles; `train` does this itself."""
    from pathlib import Path
    import torch
    from . import data as datamod
    from . import export as ex
    from . import similarity as simmod
    from . import train as trainmod
    from .vae import VAE
    out, run = Path(args.bundle), Path(args.run_dir)
    man = json.loads((out / "manifest.json").read_text())
    from .vae import widths_of
    sd = torch.load(run / "vae.pt", map_location="cpu")
    vae = VAE(widths_of(sd))
    vae.load_state_dict(sd)
    vae.eval()
    sim = simmod.from_json(json.loads((out / "similarity.json").read_text())).eval()
    split = trainmod.load_split(False)
    test = [datamod.read_log(datamod.data_dir() / p, split.get("limit")) for p in split["test"]]
    ref, xref = trainmod.pick_reference(test, vae, sim, man["training"]["seed"] + 7)
    ex.write_json(ref, out / "reference.json")
    err = ex.check_onnx_matches_torch(out / "encoder.onnx", vae.encoder, xref.numpy())
    man["files"]["reference"]["sha256"] = ex.sha256_file(out / "reference.json")
    ex.write_json(man, out / "manifest.json")
    print(f"reference.json rewritten ({len(ref['scans'])} scans); ONNX vs PyTorch max |d| {err:.2e}")


def cmd_report(args):
    """Regenerate README.md of a bundle from its manifest (no numbers are computed here:
    they all come from the manifest's metrics, written by `train`)."""
    from pathlib import Path
    from . import report
    out = Path(args.bundle)
    man = json.loads((out / "manifest.json").read_text())
    report.write_readme(out / "README.md", man)
    print(f"{out / 'README.md'} rewritten from {out / 'manifest.json'}")


def cmd_evaluate(args):
    """Revisit recall@1/@10 and self-match of a bundle on the VALIDATION building(s) (or the
    logs given with --log), computed with the bundle's own encoder.onnx and similarity.json."""
    from pathlib import Path
    from . import data as datamod
    from . import evaluate as ev
    from . import train as trainmod
    if args.log:
        logs = [datamod.read_log(p, args.limit) for p in args.log]
    else:
        split = trainmod.load_split(False)
        logs = [datamod.read_log(datamod.data_dir() / p, args.limit) for p in split["validation"]]
    import torch
    torch.set_num_threads(args.threads)
    res = ev.evaluate_bundle(Path(args.bundle), logs, args.queries, args.seed, log=lambda *a: None,
                             breakdown=args.breakdown, table3=args.table3)
    man = json.loads((Path(args.bundle) / "manifest.json").read_text())
    print(f"bundle {args.bundle} (model_id {man['model_id']}); same place = within {ev.REVISIT_M} m, "
          f"heading within {ev.REVISIT_DEG:.0f} deg, > {ev.REVISIT_S:.0f} s apart")
    for name, r in res.items():
        l2, mlp = r["embedding_l2"], r["laser2vec"]
        print(f"{name}: {mlp['queries']} revisit queries / {mlp['database']} scans")
        print(f"  laser2vec (MLP)  recall@1 {mlp['recall@1']:.3f}  recall@10 {mlp['recall@10']:.3f}")
        print(f"  embedding L2     recall@1 {l2['recall@1']:.3f}  recall@10 {l2['recall@10']:.3f}")
        f = lambda v: "-" if v is None else f"{v:.3f}"
        print(f"  self-match rate {mlp['self_match_rate']:.3f} ({mlp['self_match_queries']} random scans); "
              f"median s(q,q) {f(mlp['median_self'])}, best revisit {f(mlp['median_best_revisit'])}, "
              f"scans > 10 m away {f(mlp['median_far10m'])}")
        if args.breakdown:
            print("  recall@10 by the query's easiest revisit (queries):")
            for what in ("turn", "offset"):
                for b in l2["breakdown"][what]:
                    a, m = l2["breakdown"][what][b], mlp["breakdown"][what][b]
                    print(f"    {what} {b:>11}: {a['queries']:4d}  L2 {f(a['recall@10'])}  MLP {f(m['recall@10'])}")
        if args.table3:
            for m in ("embedding_l2", "laser2vec"):
                t = r["table3"][m]
                per = "  ".join(f"{k} {v:.3f}" for k, v in t["precision"]["identical"].items())
                print(f"  Table III-like ({m}): identical {t['mean']['identical']:.3f}, noised "
                      f"{t['mean']['noised']:.3f} (top {t['k']}; identical per template: {per})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)


def cmd_verify(args):
    from . import export as ex
    man = ex.verify_bundle(args.bundle)
    print(f"ok: {args.bundle} model_id {man['model_id']}")


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    p = argparse.ArgumentParser(prog="python3 -m training")
    sub = p.add_subparsers(dest="cmd", required=True)
    from . import train as trainmod
    pt = sub.add_parser("train", help="retrain everything and write the bundle")
    trainmod.add_args(pt)
    pb = sub.add_parser("bitmaps", help="JSON lines: ranges, angles and contract bitmap sha256 per scan")
    pb.add_argument("--log", required=True, help="CARMEN FLASER log or full-rate scans file (.gz ok)")
    pb.add_argument("--limit", type=int, default=None)
    pb.add_argument("--window", type=int, nargs=2, metavar=("FIRST", "LAST"), default=None)
    pb.add_argument("--out", default="-")
    pb.add_argument("--pose", action="store_true", help="also write the corrected pose / timestamp")
    pr = sub.add_parser("reference", help="rewrite a bundle's reference.json from its run's checkpoints")
    pr.add_argument("--bundle", default="models")
    pr.add_argument("--run-dir", required=True)
    pp = sub.add_parser("report", help="rewrite a bundle's README.md from its manifest.json")
    pp.add_argument("--bundle", default="models")
    pbe = sub.add_parser("bench", help="time a VAE / MLP training step, fp32 vs bf16 autocast")
    from . import bench as benchmod
    benchmod.add_args(pbe)
    pe = sub.add_parser("evaluate", help="revisit recall / self-match of a bundle on the validation building")
    pe.add_argument("--bundle", default="models")
    pe.add_argument("--log", nargs="*", default=None, help="log files instead of the validation split")
    pe.add_argument("--queries", type=int, default=500)
    pe.add_argument("--limit", type=int, default=None)
    pe.add_argument("--seed", type=int, default=0)
    pe.add_argument("--threads", type=int, default=1)
    pe.add_argument("--json", default=None, help="also write the numbers to this file")
    pe.add_argument("--breakdown", action="store_true",
                    help="recall@10 by how turned / how far the query's easiest revisit is")
    pe.add_argument("--table3", action="store_true",
                    help="a Table III-like partial-scan precision on each log (9 templates x 500 "
                         "injected scans, top 200; L2 and the MLP)")
    ph = sub.add_parser("head", help="train a new similarity head on a bundle's frozen embeddings (v3)")
    from . import head as headmod
    headmod.add_args(ph)
    from . import snapshot as snapmod
    psn = sub.add_parser("snapshot", help="a compact snapshot of a run directory, to commit (resume in a later session)")
    prs = sub.add_parser("restore", help="re-create a run directory from a snapshot (then train --resume)")
    snapmod.add_args(psn, prs)
    pv = sub.add_parser("verify", help="check manifest sha256s / model_id of a bundle")
    pv.add_argument("--bundle", default="models")
    args = p.parse_args(argv)
    if args.cmd == "train":
        trainmod.apply_smoke(args, argv[1:])
        trainmod.run_train(args, argv)
    elif args.cmd == "bitmaps":
        cmd_bitmaps(args)
    elif args.cmd == "reference":
        cmd_reference(args)
    elif args.cmd == "report":
        cmd_report(args)
    elif args.cmd == "bench":
        benchmod.run(args)
    elif args.cmd == "evaluate":
        cmd_evaluate(args)
    elif args.cmd == "head":
        headmod.run(args, argv)
    elif args.cmd == "snapshot":
        snapmod.cmd_snapshot(args)
    elif args.cmd == "restore":
        snapmod.cmd_restore(args)
    elif args.cmd == "verify":
        cmd_verify(args)


if __name__ == "__main__":
    main()
