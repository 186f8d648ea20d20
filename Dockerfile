# syntax=docker/dockerfile:1
# leafbot's images: one per role, each with only that role's extras (see pyproject.toml).
#
#   docker build --target cutter -t leafbot/cutter .     (or: docker-compose --profile robot build)
#
# Stages: `wheel` builds the leafbot wheel once; `runtime` is the common base (Python, a
# non-root user, the shipped configuration); `open3d-runtime` adds the system libraries
# Open3D needs. Each role stage installs the wheel with its extras:
#
#   stage         extras                 Open3D
#   world         sim                    yes
#   camera        realsense,sim          yes   (realsense: the D435i; sim: the synthetic camera)
#   perception    perception             yes
#   arm           arm                    no
#   cutter        cutter                 no
#   orchestrator  orchestrator           no
#   recorder      record                 no
#
# pyrealsense2 ships wheels for x86_64 only; on an arm64 robot computer build the camera
# image with `--build-arg CAMERA_EXTRAS=sim` and install librealsense's Python bindings from
# source (docs/deploy.md).

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY leafbot leafbot
COPY schemas schemas
COPY services services
COPY bench bench
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${PYTHON_IMAGE} AS runtime
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    LEAFBOT_CONFIG_DIR=/etc/leafbot/config
# dialout: the cutter's serial port; video and plugdev: the RealSense's USB device
RUN useradd --system --uid 10001 --user-group --groups dialout,video,plugdev \
      --home-dir /var/lib/leafbot --create-home leafbot
COPY config /etc/leafbot/config
WORKDIR /var/lib/leafbot
ENTRYPOINT ["leafbot"]

FROM runtime AS open3d-runtime
RUN apt-get update \
 && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 libgl1 \
    libegl1 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*

FROM open3d-runtime AS world
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[sim]"
USER leafbot
CMD ["world"]

FROM open3d-runtime AS camera
ARG CAMERA_EXTRAS=realsense,sim
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[${CAMERA_EXTRAS}]"
USER leafbot
CMD ["camera"]

FROM open3d-runtime AS perception
# The detector's Numba kernels, compiled into the image, in a cache folder the service's
# user may write (Numba uses a cache only where it can write), so a container's first
# detector loads them (about 0.3 s outside a container) instead of compiling (about 5 s).
ENV NUMBA_CACHE_DIR=/var/cache/leafbot-numba
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[perception]" && \
    python -c "from leafbot.services.perception.kernels import warm_up; warm_up()" && \
    chown -R leafbot "$NUMBA_CACHE_DIR"
USER leafbot
CMD ["perception"]

FROM runtime AS arm
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[arm]"
USER leafbot
CMD ["arm"]

FROM runtime AS cutter
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[cutter]"
USER leafbot
CMD ["cutter"]

FROM runtime AS orchestrator
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[orchestrator]"
USER leafbot
CMD ["orchestrator"]

FROM runtime AS recorder
RUN --mount=from=wheel,source=/wheels,target=/wheels \
    pip install "$(ls /wheels/leafbot-*.whl)[record]"
USER leafbot
CMD ["recorder"]
