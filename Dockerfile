# tagmap batch pipeline image:
#   docker run ... tagmap BuildTagMap --scene-dir /scene --out-dir /out --local-scheduler
#   docker run ... --entrypoint tagmap tagmap tags /out
#
# Installs the runtime requirements (requirements.txt with constraints.txt, the pins `make setup`
# uses; no test or lint tools) and the tagmap wheel built in the first stage (schemas, data and the
# pipeline's luigi.cfg are package data). From PyPI, torch==2.13.0 resolves to the CUDA build, which
# is what GPU batch runs need (run with `--gpus all` and `--tagger-device cuda`); on the project's
# CPU machines `make setup` takes a local CPU wheel instead. open3d-cpu 0.20 needs Debian's
# libusb-1.0-0.
FROM python:3.11-slim-bookworm AS wheel

ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
WORKDIR /src
COPY pyproject.toml README.md ./
COPY tagmap ./tagmap
COPY pipeline ./pipeline
COPY schemas ./schemas
COPY data ./data
RUN pip wheel --no-deps -w /dist .

FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0=2:1.0.26-1 libgomp1=12.2.0-14+deb12u1 \
    && rm -rf /var/lib/apt/lists/*

# The image runs as uid 1000: an output folder mounted at /out must be writable by it
# (`chown 1000 OUT`, or run with `--user "$(id -u):$(id -g)"`).
RUN useradd --create-home --uid 1000 tagmap \
    && mkdir -p /models /out \
    && chown 1000:1000 /models /out
# RAM / RAM++ checkpoints (huggingface_hub cache) and tagmap's model records, in one volume that
# outlives containers: `--entrypoint tagmap ... models download ram_plus_swin_large_14m` once.
ENV HF_HOME=/models/huggingface \
    TAGMAP_MODELS=/models/tagmap
VOLUME /models

# Runtime dependencies first (cached layer): the same pinned files as `make setup`.
COPY requirements.txt constraints.txt /tmp/requirements/
RUN pip install -r /tmp/requirements/requirements.txt -c /tmp/requirements/constraints.txt

COPY --from=wheel /dist /tmp/dist
RUN pip install --no-deps /tmp/dist/tagmap-*.whl && rm -rf /tmp/dist /tmp/requirements && pip check

USER 1000:1000
WORKDIR /home/tagmap
# the pipeline package reads its own luigi.cfg ([retcode], [tagger]) when the working folder has none
ENTRYPOINT ["luigi", "--module", "pipeline"]
CMD ["--help"]
