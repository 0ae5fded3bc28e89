# BiDex in a container: runs the same README commands (make demo / make test).
# Build from the repository root:  docker build -f docker/Dockerfile -t bidex .
# Run (the ROS graph's Fast DDS shared-memory transport needs more than Docker's 64 MB
# /dev/shm, see docker/README.md):
#   docker run --rm --shm-size=1g -v "$PWD/out:/bidex/out" bidex              # make demo
#   docker run --rm --shm-size=1g bidex make test
# Not built or run in this project's CI: the project's machines have no Docker engine.
FROM python:3.11-slim-bookworm

# Compilers and cmake for the ROS interface build; libusb for open3d; EGL (mesa) for
# MuJoCo's headless offscreen rendering (MUJOCO_GL=egl).
RUN apt-get update && apt-get install -y --no-install-recommends \
        build-essential cmake git make libusb-1.0-0 libegl1 libgl1 libgles2 libglvnd0 \
        libegl-mesa0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /bidex
# docker/Dockerfile.dockerignore keeps the host's .venv, build trees, data and outputs out.
COPY . /bidex
ENV MUJOCO_GL=egl \
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
# Set-up happens at build time so `docker run` starts straight into the job.
RUN make setup

# The main job: launch the ROS 2 graph in simulation, request a grasp, execute, report
# (out/demo/demo.json, out/demo/demo.png). `bidex demo --offline` needs no ROS graph.
CMD ["make", "demo"]
