# tagmap batch pipeline image: `docker run ... tagmap BuildTagMap --scene-dir /data/scene --out-dir /data/out --local-scheduler`
#
# Installs exactly what `make setup` installs: requirements.txt with constraints.txt, then the project
# itself (no dependencies of its own). From PyPI, torch==2.13.0 resolves to the CUDA build, which is
# what GPU batch runs need (run with `--gpus all`); on the project's CPU machines `make setup` takes a
# local CPU wheel instead. open3d-cpu 0.20 needs Debian's libusb-1.0-0.
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_NUM_THREADS=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends libusb-1.0-0=2:1.0.26-1 libgomp1=12.2.0-14+deb12u1 \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 1000 tagmap \
    && mkdir -p /models \
    && chown 1000:1000 /models
# RAM / RAM++ checkpoints (huggingface_hub cache) and tagmap's model records, in one volume that
# outlives containers: `--entrypoint tagmap ... models download ram_plus_swin_large_14m` once.
ENV HF_HOME=/models/huggingface \
    TAGMAP_MODELS=/models/tagmap
VOLUME /models
WORKDIR /opt/tagmap

# Dependencies first (cached layer): the same pinned files as `make setup`.
COPY requirements.txt constraints.txt ./
RUN pip install -r requirements.txt -c constraints.txt

COPY pyproject.toml README.md ./
COPY tagmap ./tagmap
COPY pipeline ./pipeline
COPY schemas ./schemas
COPY data ./data
RUN pip install --no-deps -e . && pip check

USER 1000:1000
# the pipeline package reads its own luigi.cfg ([retcode], [tagger]) when the working folder has none.
ENTRYPOINT ["luigi", "--module", "pipeline"]
CMD ["--help"]
