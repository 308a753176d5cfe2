"""The Shape As Points document's Table 1 on our sofas: ``compare-spaces`` on the 80-sofa
collection of the shape-space benches (56 train, 16 test, 8 validation; made when missing).

    .venv/bin/python bench/compare_bench.py [--models deepsdf onet sap] [--noise 0.005 0.025]
                                            [--methods poisson neural sap] [--shapes N] [--doc]

Everything is the command's (``core/eval/compare.py``): each model trained with its fast preset in
``out/bench/compare/sofa/models/`` (or reused from there), every test sofa's 3,000-point cloud
with noise σ, the per-shape methods on the same clouds, the figures. Results are cached in
``out/bench/compare/sofa/results.json``, so a second run only adds what is missing (what other
code left there is removed first). ``--doc``
writes the table, the figure link and the training times into docs/benchmarks.md (section
``compare``) and copies the first figure to docs/figures/compare_spaces.png.
"""

from __future__ import annotations

import argparse
import shutil

from common import (
    ROOT,
    SOFAS,
    bench_collection,
    isolate_blender_profile,
    load_resumable,
    save_resumable,
    update_doc,
)
from PIL import Image

from blender_sdf_recon.core.eval import compare

OUT = ROOT / "out" / "bench" / "compare" / "sofa"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["deepsdf", "onet", "sap"])
    ap.add_argument("--noise", nargs="+", type=float, default=[0.005, 0.025])
    ap.add_argument("--methods", nargs="*", default=list(compare.METHODS))
    ap.add_argument("--shapes", type=int, default=None)
    ap.add_argument("--figure", action=argparse.BooleanOptionalAction, default=True)
    ap.add_argument("--doc", action="store_true")
    ns = ap.parse_args()
    coll = bench_collection(SOFAS)
    # the command reuses the models and results it finds in OUT: only those this code made
    marker = OUT.parent / "sofa.code.json"
    if OUT.exists() and not load_resumable(marker):
        shutil.rmtree(OUT)
    OUT.mkdir(parents=True, exist_ok=True)
    save_resumable(marker, {"out": str(OUT)})
    report = compare.run(coll, ns.models, ns.noise, ns.methods, OUT, shapes=ns.shapes,
                         echo=print)
    md = (OUT / "table.md").read_text()
    print(md)
    pngs = []
    if ns.figure:
        isolate_blender_profile()
        import bpy

        from blender_sdf_recon.blender import figure

        bpy.ops.wm.read_homefile(use_empty=True)
        pngs = figure.compare_figures(report, coll, 3000, shapes=ns.shapes)
        print(*pngs, sep="\n")
    if ns.doc:
        lines = [md, "Training (fast presets, one thread): the training loop's seconds as each "
                 "space file records them, its data (samples, labelled points, target grids) "
                 "cached before; other jobs shared the 2 cores while these trained, so they are "
                 "upper bounds:", ""]
        for key, info in report.models.items():
            seconds = info.get("seconds")
            lines.append(f"- {key}: {seconds:.0f} s" if seconds is not None else f"- {key}")
        if pngs:
            dest = ROOT / "docs" / "figures" / "compare_spaces.png"
            dest.parent.mkdir(parents=True, exist_ok=True)
            # 256 colours: the grey shading and two materials lose nothing visible, and the
            # committed figure stays under 1 MiB
            with Image.open(pngs[0]) as im:
                im.convert("RGB").quantize(256).save(dest, optimize=True)
            lines += ["", "![compare-spaces, four test sofas](figures/compare_spaces.png)"]
        update_doc("compare", "\n".join(lines))


if __name__ == "__main__":
    main()
