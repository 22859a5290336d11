"""Tokenizer benchmark: reconstruction quality (held-out corpus vs clay) and encode/decode speed.

    python -m benchmarks.bench_tokenizer [--quick] [--threads 1] [--regenerate-clay]

Prints a Markdown section. Baselines measured in the same run: quality is reported as clay / held-out
corpus (target <= 1.5) next to the clay sampling floor; speed as the CPU preset against the official
`pointbert` dimensions. Timings are the best of a few repeats (the machine is shared), one thread unless
told otherwise. --quick times the pointbert preset at batch 2500 on 250 clouds and scales by 10 (labelled).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch

from benchmarks import best_time

from services.model.dvae import DiscreteVAE
from sculptbot.apps.tokenizer_eval import WEIGHTS, load_tokenizer, quality_report

DECODE_TARGET_S = 3.0      # 2500 candidates per planning step: the model service's scoring budget
CHUNK = 100                # clouds per forward at batch 2500 (bounds memory; 100 was fastest here)


@torch.no_grad()
def time_preset(model: DiscreteVAE, batch: int, repeats: int, sample: int | None = None) -> dict[str, float]:
    """Seconds to encode / decode `batch` clouds (chunked). With `sample`, time that many and scale."""
    n = sample or batch
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 2048, 3, generator=g)
    x = x / x.norm(dim=-1, keepdim=True).amax(1, keepdim=True)
    chunks = [x[i:i + CHUNK] for i in range(0, n, CHUNK)]
    encoded = [model.encode(c) for c in chunks]

    def enc():
        for c in chunks:
            model.encode(c)

    def dec():
        for tok, centre in encoded:
            model.decode(tok, centre)

    scale = batch / n
    return {"encode_s": best_time(enc, repeats) * scale, "decode_s": best_time(dec, repeats) * scale,
            "extrapolated": sample is not None}


def speed_table(quick: bool) -> list[str]:
    models = {"cpu (trained weights)": load_tokenizer() if WEIGHTS.exists() else DiscreteVAE.from_preset("cpu"),
              "pointbert (official dims, random init)": DiscreteVAE.from_preset("pointbert")}
    rows, res = [], {}
    for name, model in models.items():
        model.eval()
        params = sum(p.numel() for p in model.parameters()) / 1e6
        b1 = time_preset(model, 1, repeats=5)
        big_reps = 3 if name.startswith("cpu") else 1
        sample = 250 if (quick and name.startswith("pointbert")) else None
        b2500 = time_preset(model, 2500, repeats=big_reps, sample=sample)
        res[name] = b2500
        note = " (250 timed, x10)" if b2500["extrapolated"] else ""
        rows.append(f"| {name} | {params:.2f} M | {b1['encode_s'] * 1e3:.1f} ms | {b1['decode_s'] * 1e3:.1f} ms | "
                    f"{b2500['encode_s']:.2f} s{note} | {b2500['decode_s']:.2f} s{note} |")
    cpu, pb = res["cpu (trained weights)"], res["pointbert (official dims, random init)"]
    ok = "meets" if cpu["decode_s"] <= DECODE_TARGET_S else "MISSES"
    return ["| preset | params | encode b1 | decode b1 | encode b2500 | decode b2500 |",
            "|---|---|---|---|---|---|", *rows, "",
            f"CPU preset vs pointbert at batch 2500: encode x{pb['encode_s'] / cpu['encode_s']:.1f} faster, "
            f"decode x{pb['decode_s'] / cpu['decode_s']:.1f} faster. Decode 2500 in {cpu['decode_s']:.2f} s: "
            f"{ok} the {DECODE_TARGET_S:.0f} s budget."]


def quality_section(regenerate_clay: bool) -> list[str]:
    if not WEIGHTS.exists():
        return [f"No trained weights at {WEIGHTS}: quality not measured."]
    q = quality_report(load_tokenizer(), regenerate_clay=regenerate_clay)
    h, c = q["heldout"], q["clay"]
    lines = [f"Clay clouds: {q['clay_count']} ({len(q['clay_states'])} states x 2 samplings), {q['clay_source']}; "
             f"mean radius {q['clay_radius_mm']:.1f} mm. Argmax tokens.", "",
             "| data | CD-L1 (unit sphere) | CD-L2 pytorch3d (unit sphere) | mean NN both ways, robot frame |",
             "|---|---|---|---|",
             f"| held-out corpus ({q['heldout_count']}) | {h['cd_l1']:.4f} | {h['cd_l2']:.5f} | - |",
             f"| clay (never seen) | {c['cd_l1']:.4f} | {c['cd_l2']:.5f} | {c['mm']:.2f} mm (max {q['clay_max_mm']:.2f}) |",
             f"| clay sampling floor (two samplings) | - | - | {q['sampling_floor_mm']:.2f} mm |", "",
             "| clay state | CD-L1 | CD-L2 | mm |", "|---|---|---|---|"]
    lines += [f"| {k} | {v['cd_l1']:.4f} | {v['cd_l2']:.5f} | {v['mm']:.2f} |" for k, v in q["clay_states"].items()]
    ok1 = "meets" if q["ratio_l1"] <= 1.5 else "MISSES"
    ok2 = "meets" if c["mm"] <= 2.0 else "MISSES"
    lines += ["", f"Clay / held-out: CD-L1 x{q['ratio_l1']:.2f}, CD-L2 x{q['ratio_l2']:.2f} ({ok1} the <= 1.5 target "
              f"on CD-L1). Clay mean surface error {c['mm']:.2f} mm ({ok2} the <= 2 mm target)."]
    return lines


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--regenerate-clay", action="store_true", help="rebuild the clay clouds from ClaySim")
    p.add_argument("--skip-speed", action="store_true")
    p.add_argument("--skip-quality", action="store_true")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = ["## Tokenizer (Point-BERT dVAE)", "", f"torch {torch.__version__}, {args.threads} thread(s).", ""]
    if not args.skip_quality:
        out += ["### Reconstruction quality", "", *quality_section(args.regenerate_clay), ""]
    if not args.skip_speed:
        out += ["### Speed (CPU)", "", *speed_table(args.quick), ""]
    print("\n".join(out))


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()
