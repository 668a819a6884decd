# Two images from one file, sized by role (compose.yaml picks one per service):
#
#   flextrack-slim:latest  router, robot emulator, teleop, rr_bridge   (no torch, no plotting)
#   flextrack:latest       inference and the coordinator: the slim image's layers + torch,
#                          matplotlib, typer, mcap (the default, last stage)
#
#   docker compose build                      # both, as compose.yaml names them
#   docker build --target slim -t flextrack-slim:latest .
#   docker build -t flextrack:latest .        # CPU torch: --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cpu
#
# Versions come from pyproject.toml only; FULL_ONLY names the packages the slim image leaves
# out. docs/deployment.md lists the measured sizes.
ARG BASE=python:3.11-slim

# --- reqs: the two requirement lists from pyproject.toml, so that only a change of its
# dependencies (not of its tool settings) rebuilds the layers below
FROM ${BASE} AS reqs
# (rich stays in slim: the teleop service draws its screen with it)
ARG FULL_ONLY="torch matplotlib typer mcap"
COPY pyproject.toml /tmp/pyproject.toml
RUN python -c "import re, sys, tomllib; \
deps = tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']; \
full_only = set(sys.argv[1].split()); \
name = lambda d: re.split(r'[<>=!~ ;\[]', d, maxsplit=1)[0].lower(); \
open('/tmp/slim.txt', 'w').write('\n'.join(d for d in deps if name(d) not in full_only) + '\n'); \
open('/tmp/full.txt', 'w').write('\n'.join(deps) + '\n')" "$FULL_ONLY"

# --- build: the dependencies of the slim image in a venv (compilers are here if a sdist needs them)
FROM ${BASE} AS build
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY --from=reqs /tmp/slim.txt /tmp/slim.txt
RUN python -m venv /opt/venv && /opt/venv/bin/pip install -r /tmp/slim.txt
# Prune what no service loads (~0.8 GB): the other robots of example-robot-data (Baxter's URDF
# and meshes stay), pybullet's bundled sample data and gym envs, the debug info of the
# extension modules built with it (pybullet alone carries 126 MB of it), SCS's MKL backend
# (105 MB; cvxpy pulls SCS in, teleop solves with Clarabel, and SCS's "auto" backend falls
# back to its bundled QDLDL when _scs_mkl is missing) and the packages' own test suites
# (`tests` folders, 70 MB; never imported at run time, `numpy.testing` etc. stay). Only
# files with a .debug_info section are stripped, never the auditwheel-patched libraries in
# *.libs/. The check at the end imports and runs what the slim services use.
RUN set -eu; sp=$(/opt/venv/bin/python -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])'); \
    robots="$sp/cmeel.prefix/share/example-robot-data/robots"; \
    find "$robots" -mindepth 1 -maxdepth 1 ! -name baxter_description -exec rm -rf {} +; \
    rm -rf "$sp/pybullet_data" "$sp/pybullet_envs" "$sp/pybullet_examples" "$sp/pybullet_robots"; \
    rm -f "$sp"/scs/_scs_mkl*.so "$sp/scs/LICENSE-INTEL-MKL.txt"; \
    find "$sp" -type d -name tests -prune -exec rm -rf {} +; \
    if ! command -v strip >/dev/null; then \
      apt-get update -qq && apt-get install -y -qq --no-install-recommends binutils >/dev/null; fi; \
    find /opt/venv -name '*.so*' -type f ! -path '*.libs/*' | while read -r f; do \
      if readelf -S "$f" 2>/dev/null | grep -q '\.debug_info'; then strip --strip-debug "$f"; fi; \
    done; \
    /opt/venv/bin/python -c "import zenoh, pybullet, cvxpy, scipy, msgpack, RobotRaconteur, numba; \
import numpy as np; x = cvxpy.Variable(2); \
p = cvxpy.Problem(cvxpy.Minimize(cvxpy.sum_squares(x - 1)), [x <= 0.5]); \
[p.solve(solver=s) or np.testing.assert_allclose(x.value, 0.5, atol=1e-3) for s in ('CLARABEL', 'SCS')]; \
assert numba.njit(lambda a: a.sum())(np.ones(3)) == 3.0"; \
    ls "$robots/baxter_description/urdf/baxter.urdf" >/dev/null

# --- os: the base without its compilers and docs. A base made from Debian packages (see
# ../shared/tools/container-setup.sh) carries gcc, binutils and perl (~0.5 GB); the official
# python:3.11-slim has none of them, and then this only removes docs.
FROM ${BASE} AS os
RUN set -eu; \
    dev=$(dpkg-query -W -f '${Package}\n' | grep -xE \
      '(gcc|g\+\+|cpp)(-[0-9]+)?|build-essential|dpkg-dev|make|binutils.*|lib(gcc|stdc\+\+)-[0-9]+-dev|libc6-dev|libc-dev-bin|linux-libc-dev|(lib)?python3(\.[0-9]+)?-dev|perl|perl-modules-.*|libperl.*' \
      || true); \
    if [ -n "$dev" ]; then \
      apt-mark manual $(dpkg-query -W -f '${Package}\n' | grep -xE \
        'python3(\.[0-9]+)?(-minimal|-venv)?|libpython3(\.[0-9]+)?-(minimal|stdlib)|python3-pip|python-is-python3|ca-certificates|libgomp1|passwd' \
        || true) >/dev/null; \
      DEBIAN_FRONTEND=noninteractive apt-get purge -y -qq --auto-remove $dev >/dev/null; \
    fi; \
    rm -rf /var/lib/apt/lists/* /var/cache/apt/* /usr/share/doc/* /usr/share/man/* /usr/share/info/*

# --- runtime: that base as one layer (so what was removed is not in the image), plus the venv
FROM scratch AS runtime
COPY --from=os / /
ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin \
    LANG=C.UTF-8 \
    PYTHONUNBUFFERED=1 \
    PYTHONPATH=/app \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLBACKEND=Agg
# unprivileged at run time; /data is the workdir, its parts are volumes (compose.yaml) that
# take this ownership when first mounted
RUN useradd --create-home --uid 1000 flextrack \
 && mkdir -p /data/data /data/models /data/studies /data/report /data/logs /app \
 && chown -R flextrack /data
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
EXPOSE 7447

# --- torch: everything else of pyproject.toml on top (torch==2.13.0, the CPU wheel: pass
# TORCH_INDEX=https://download.pytorch.org/whl/cpu, or mount a pip.conf naming a local wheel
# directory into the build, docs/deployment.md; a mount, unlike an ARG, leaves the cache alone)
FROM runtime AS torch
ARG TORCH_INDEX=""
COPY --from=reqs /tmp/full.txt /tmp/full.txt
RUN pip install ${TORCH_INDEX:+--extra-index-url "$TORCH_INDEX"} -r /tmp/full.txt \
 && python -c "import torch, matplotlib, typer; assert torch.__version__.startswith('2.13.0')" \
 && rm /tmp/full.txt

# The code last: an edit rebuilds only these small layers. compose.yaml and config/ ship with
# it, so the coordinator in a container needs nothing from a source checkout.
FROM runtime AS slim
COPY compose.yaml compose.multihost.yaml ./
COPY config ./config
COPY shared ./shared
COPY services ./services
USER flextrack
# every service of this image imports (a package left out of slim.txt fails the build here)
RUN for s in router robot_emulator teleop rr_bridge; do python -m services.$s --help >/dev/null; done
CMD ["python", "-m", "services.router", "--help"]

FROM torch AS full
USER flextrack
# matplotlib's font cache, built once here instead of at every `run --rm coordinator`
RUN python -c "import matplotlib.font_manager"
COPY compose.yaml compose.multihost.yaml ./
COPY config ./config
COPY shared ./shared
COPY services ./services
RUN for s in inference coordinator; do python -m services.$s --help >/dev/null; done
CMD ["python", "-m", "services.coordinator", "--help"]
