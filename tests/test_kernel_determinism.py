"""A seeded objective evaluation gives the same energies in the process that builds the numba
colour kernel as in a later process that loads it from the cache (engine/objective/_kernel.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("numba")

ROOT = Path(__file__).resolve().parents[1]

# a tiny scene (synthetic model, 256² photo, 300 points, 12 members); prints energies bit-exactly
SCRIPT = r"""
import json, sys
import numpy as np
from engine.model import synthetic_model
from engine.objective import Objective, ParameterLayout, RHO
from engine.objective import _kernel
from engine.render import Camera, Light, render

m = synthetic_model()
a, b = m.sample(np.random.default_rng(1))
cam = Camera(np.diag([1.0, -1, -1]), [0, 0, 900], 1200, 128, 128, 256, 256)
light = Light(direction=[0.2, -0.3, -0.93], ambient=[0.5, 0.55, 0.5], diffuse=[0.45, 0.4, 0.4],
              specular=0.1, shininess=18)
img = render(m.shape(0.5 * a), np.clip(m.colour(0.5 * b), 0, 1), m.triangles, cam, light,
             background=np.array([0.2, 0.3, 0.4])).to_uint8()
lay = ParameterLayout(m.n_shape, m.n_colour)
x = lay.x_init.copy()
x[lay.rho0 + RHO["specular"]] = 0.1
obj = Objective(m, img, lay, cam, None, n_points=300, rng=0)
X = np.clip(x + 0.05 * np.random.default_rng(5).standard_normal((12, lay.size)) * (lay.upper - lay.lower),
            lay.lower, lay.upper)
X[:, lay.rho0 + RHO["shininess"]] = 20.0        # the default, integer exponent kernel
e = obj.energy_full(X)
st = _kernel._colour_kernel_int.stats
print(json.dumps({"energies": [float(v).hex() for v in e], "broken": _kernel._BROKEN,
                  "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""


def _run(cache_dir: Path) -> dict:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir), NUMBA_NUM_THREADS="1")
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    done = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_energies_equal_in_the_compiling_and_the_cache_loading_process(tmp_path):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    first = _run(cache)                       # empty cache: the kernel is built in this run
    assert any(cache.rglob("*.nbc")), "the first run left no compiled kernel in NUMBA_CACHE_DIR"
    second = _run(cache)                      # filled cache: loaded, not compiled
    assert first["broken"] == [] and second["broken"] == []     # the numba kernel, not numpy
    assert second["hits"] == 1 and second["misses"] == 0
    assert first["energies"] == second["energies"]


@pytest.mark.parametrize("features, shape", [
    ("+sse4.2,+avx,+avx2,+fma,-avx512f", (8, 1)),
    ("+sse4.2,+avx,+avx2,+fma,+avx512f,+avx512bw", (16, 2)),
    ("+sse4.2,-avx2,-avx512f", None),
    ("+neon", None),
])
def test_the_kernel_forces_the_vector_shape_of_its_instruction_set(monkeypatch, features, shape):
    import llvmlite.binding as llvm

    from engine.objective import _kernel

    class Features:
        def flatten(self):
            return features

    monkeypatch.setattr(llvm, "get_host_cpu_features", lambda: Features())
    assert _kernel._vector_shape() == shape
    seen = []
    monkeypatch.setattr(llvm, "set_option", lambda _name, option: seen.append(option))
    with _kernel._wide_vectors():
        inside = list(seen)
    if shape is None:
        assert seen == []
    else:   # forced around the compile, and LLVM's own choice restored straight after
        assert inside == [f"-force-vector-width={shape[0]}", f"-force-vector-interleave={shape[1]}"]
        assert seen[2:] == ["-force-vector-width=0", "-force-vector-interleave=0"]
