# One image for every role of a run: orchestrator, world, robot, panel.
#
# Built by `formation image` (formation/deploy/containers.py), which puts this file and
# a wheelhouse of the project and its dependencies (`pip wheel`, built on the
# host) in a build context, so the build needs no registry: pip installs with
# --no-index from the wheelhouse. BASE is any image with Python 3.11 and venv:
# `formation image` uses a Debian bookworm image it makes with debootstrap when
# no other is given or present.
ARG BASE=zenoh-formation-base:bookworm
FROM ${BASE}

COPY wheelhouse /tmp/wheelhouse
RUN python3 -m venv /opt/formation \
    && /opt/formation/bin/pip install --no-index --find-links /tmp/wheelhouse --no-cache-dir zenoh-formation \
    && rm -rf /tmp/wheelhouse
ENV PATH=/opt/formation/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    MPLBACKEND=Agg
WORKDIR /work
ENTRYPOINT ["formation"]
CMD ["--help"]
