# BiDex in a container: runs the same README commands (make demo / make test).
# Build from the repository root:  docker build -f docker/Dockerfile -t bidex .
# Not built or run in this project's CI: the project's machines have no Docker engine.
FROM python:3.11-slim-bookworm

# Compilers and cmake for the ROS interface build; libusb for open3d; EGL/OSMesa-free
# software rendering comes from MuJoCo's EGL path via libegl + mesa.
RUN apt-get update && apt-get install -y --no-install-recommends \
        build-essential cmake git make libusb-1.0-0 libegl1 libgl1 libgles2 libglvnd0 \
        libegl-mesa0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /bidex
COPY . /bidex
ENV MUJOCO_GL=egl \
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Set-up happens at build time so `docker run` starts straight into the job.
RUN make setup

CMD ["make", "demo"]
