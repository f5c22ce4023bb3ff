"""Write what the package ships for its own studies (hessdsl/compile/seed): the generated
code of every study in models/ and examples/ and of every objective it declares (read by
hessdsl.compile.cache where the cache folder has none), and the native libraries of each
study's kernels and vehicle loops for its own objective (every objective it declares for the
studies in models/), built for any processor of this
platform (``native/``, hessdsl.solve.native.PORTABLE), and of its kernel with the design loop
innermost (hessdsl.solve.lanes), for any x86-64-v3 and any x86-64-v4 processor:

    python tests/seed.py

Run it after an edit of the code generator (tests/test_seed.py says when). It compiles in a
fresh process on an empty cache folder with the shipped entries turned off, so every entry
is derived by the generator as it is now, and replaces the folder's contents with them.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SEED = REPO / "hessdsl" / "compile" / "seed"


def shipped_studies() -> list[tuple[Path, str, str]]:
    """(file, study name, which objectives' libraries: "every" or "own") of every study in
    models/ (every objective: the default study, whose objectives the README runs) and
    examples/ (its own)."""
    return [(f, name, objectives) for folder, objectives in (("models", "every"),
                                                             ("examples", "own"))
            for f in sorted((REPO / folder).glob("*.hess"))
            for name in re.findall(r"^study\s+(\w+)", f.read_text(encoding="utf-8"), re.M)]


# In the fresh process: load each study, derive every objective it declares, and run one
# design of each batch of its own objective (its kernels' and vehicle's libraries); of every
# objective it declares for the studies in models/ (the paper's: energy, tco, energy_cs).
DERIVE = """
import sys
import hessdsl
from hessdsl.solve.designs import subset
from hessdsl.solve.lanes import lanes_kernel
from hessdsl.solve.pmp import design_constraint_failures, kernel_arrays, objective_kernel, simulate
for path, name, every in zip(sys.argv[1::3], sys.argv[2::3], sys.argv[3::3]):
    study = hessdsl.load(path, study_name=name)
    declared = study.compiled.objectives()
    for objective in declared:
        study.batches(objective)
    for objective in list(declared.values()) if every == "every" else [study.compiled.objective]:
        for batch in study.batches(objective):
            # a design whose sizing holds (the cycle of one that fails is not run)
            ok = [d for d, r in enumerate(design_constraint_failures(batch.group)) if r is None]
            one = subset(batch.group, ok[:1] or [0])
            drive = study.drive(one, batch.cycle)
            simulate(one, drive, objective)
            # the kernel with the design loop innermost, which a sweep runs (solve/lanes)
            group, kernel = objective_kernel(one, objective)
            lanes = lanes_kernel(kernel, kernel_arrays(group, kernel, drive), build=True)
            if lanes is not None:
                lanes.build_every_level()
"""


def main() -> None:
    with tempfile.TemporaryDirectory(prefix="hess-seed-") as tmp:
        env = dict(os.environ, HESS_CACHE_DIR=tmp, HESS_NO_SEED="1", HESS_NATIVE_PORTABLE="1",
                   PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
        env.pop("HESS_NO_CACHE", None)
        args = [str(a) for study in shipped_studies() for a in study]
        subprocess.run([sys.executable, "-c", DERIVE, *args], env=env, check=True)
        shutil.rmtree(SEED, ignore_errors=True)
        for entry in [*Path(tmp).glob("**/*.json"), *Path(tmp).glob("kernels/native/*.so")]:
            relative = entry.relative_to(tmp)
            if relative.parts[0] == "kernels":  # of the cache's generated modules: their
                if relative.parts[1] != "native":  # libraries only, not numba's own cache
                    continue
                relative = relative.relative_to("kernels")
            (SEED / relative).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(entry, SEED / relative)
    print(f"{len(list(SEED.glob('**/*.json')))} entries and "
          f"{len(list(SEED.glob('native/*.so')))} libraries in {SEED.relative_to(REPO)}")


if __name__ == "__main__":
    main()
