"""The environment of a ROS process of this project (no ROS import here).

The custom interfaces (``bidex_interfaces``) are built into ``ros_ws/install`` by
``scripts/setup_ros.sh``, which also writes ``ros_ws/install/env.json``::

    {"prepend": {"PYTHONPATH": "...", "LD_LIBRARY_PATH": "..."},
     "set": {"AMENT_PREFIX_PATH": "...", "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}}

:func:`ros_env` turns that into the environment of a child process: the ``prepend`` paths go
in front of the inherited ones, the ``set`` values replace them, and on top of that

- nothing in this project may send traffic off the loopback interface, or listen beyond it:
  ``FASTRTPS_DEFAULT_PROFILES_FILE`` and ``FASTDDS_DEFAULT_PROFILES_FILE`` = :data:`FASTDDS_PROFILE`
  (unless a profile is already set), which allows only shared memory and UDPv4 on 127.0.0.1
  (``interfaceWhiteList``, ``useBuiltinTransports`` false, loopback initial peers, no
  multicast), with ``ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT`` so that rmw_fastrtps keeps
  it (:func:`discovery_range`); with another profile ``LOCALHOST``. ``ROS_STATIC_PEERS``
  removed;
- ``ROS_DOMAIN_ID`` = the given domain id (default: the inherited one, else 0);
- the repository root on ``PYTHONPATH`` (``python -m bidex_sim_bridge.node`` from any cwd),
  ``PYTHONUNBUFFERED=1`` (prefixed logs line by line) and ``MUJOCO_GL=egl`` unless set;
- the profile's shared-memory transport has a 16 MiB segment: rmw_fastrtps's own (LOCALHOST
  range) is 512 KiB, too small for the 1.2 MB depth images: on a loaded machine 40-90 % of
  the best-effort (sensor-data QoS) images were lost; with the bigger segment none were
  (measured here);
- ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` removed, so the child runs the ROS wheels' bootstrapper
  itself: it re-executes the interpreter once (same pid) with the wheels' library folders on
  ``LD_LIBRARY_PATH`` (how the PyPI ROS 2 wheels find their libraries).

Without ``env.json`` (an install tree built by hand) the same values are derived from the
install tree's layout, as ``ros_ws/install/env.sh`` does.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path

from bidex.paths import ROOT

INSTALL = ROOT / "ros_ws" / "install"
#: DDS domain ids that are safe on Linux with Fast DDS's port mapping (ROS 2 docs: 0-101;
#: 215-232 are also usable but collide with nothing here either way).
MAX_DOMAIN_ID = 232
SHM_SEGMENT_BYTES = 16 * 1024 * 1024
#: participants (processes) per domain the loopback discovery reaches: initial peers are
#: 127.0.0.1 at the first this-many participant ports (Fast DDS's default is 4)
MAX_PARTICIPANTS = 32
#: how long peers keep a silent participant (a process killed without goodbye) [s], and how
#: often each announces itself. Fast DDS's 20 s meant a restarted node's service was still
#: matched to its dead predecessor for that long, and a request sent meanwhile could go to the
#: dead one only and be lost; the launcher waits this long before a respawn.
LEASE_S = 5
LEASE_ANNOUNCEMENT_S = 1
#: the transport id that marks the profile as this project's loopback-only one
#: (bidex_common.ros_node.LOOPBACK_TRANSPORT_ID reads the same word)
LOOPBACK_TRANSPORT_ID = "bidex_udp_loopback"
FASTDDS_PROFILE = f"""<?xml version="1.0" encoding="UTF-8" ?>
<!-- BiDex (bidex/ros_env.py): loopback only (UDPv4 on 127.0.0.1 alone, for sending and
     receiving) and a large shared-memory segment for the camera images. -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>bidex_shm</transport_id>
      <type>SHM</type>
      <segment_size>{SHM_SEGMENT_BYTES}</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>{LOOPBACK_TRANSPORT_ID}</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
      <maxInitialPeersRange>{MAX_PARTICIPANTS}</maxInitialPeersRange>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="bidex_default" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>bidex_shm</transport_id>
        <transport_id>{LOOPBACK_TRANSPORT_ID}</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>{LEASE_S}</sec></leaseDuration>
          <leaseAnnouncement><sec>{LEASE_ANNOUNCEMENT_S}</sec></leaseAnnouncement>
        </discovery_config>
        <initialPeersList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </initialPeersList>
        <metatrafficUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </metatrafficUnicastLocatorList>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


class RosEnvError(RuntimeError):
    """The ROS install tree is missing or unreadable (the message says what to run)."""


def install_available(install: str | Path = INSTALL) -> bool:
    """True when the interface install tree exists (the ROS set-up has been run)."""
    return Path(install).is_dir()


def check_domain_id(domain_id: int) -> int:
    d = int(domain_id)
    if not 0 <= d <= MAX_DOMAIN_ID:
        raise ValueError(f"ROS_DOMAIN_ID must be in [0, {MAX_DOMAIN_ID}], got {domain_id}")
    return d


def default_domain_id(base_env: Mapping[str, str] | None = None) -> int:
    """The inherited ``ROS_DOMAIN_ID`` if set (and valid), else 0 (ROS's default)."""
    env = os.environ if base_env is None else base_env
    value = env.get("ROS_DOMAIN_ID", "").strip()
    return check_domain_id(int(value)) if value else 0


def env_spec(install: str | Path = INSTALL) -> dict[str, dict[str, str]]:
    """``{"prepend": {...}, "set": {...}}`` from ``env.json`` (or derived from the tree)."""
    install = Path(install)
    if not install.is_dir():
        raise RosEnvError(
            f"{install} does not exist: build the ROS interfaces first "
            "(`bash scripts/setup_ros.sh .venv`, part of `make setup`)"
        )
    path = install / "env.json"
    if path.is_file():
        try:
            spec = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise RosEnvError(f"{path}: cannot read ({exc})") from exc
        if not isinstance(spec, dict):
            raise RosEnvError(f"{path}: expected a JSON object")
        return {
            "prepend": {str(k): str(v) for k, v in (spec.get("prepend") or {}).items()},
            "set": {str(k): str(v) for k, v in (spec.get("set") or {}).items()},
        }
    return _derive_spec(install)


def _derive_spec(install: Path) -> dict[str, dict[str, str]]:
    pyver = f"python{sys.version_info[0]}.{sys.version_info[1]}"
    pp, ld, ament = [], [], []
    for pkg in sorted(p for p in install.iterdir() if p.is_dir()):
        marker = pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg.name
        if not marker.exists():
            continue
        site = pkg / "lib" / pyver / "site-packages"
        if site.is_dir():
            pp.append(str(site))
        if (pkg / "lib").is_dir():
            ld.append(str(pkg / "lib"))
        ament.append(str(pkg))
    prefix = sys.prefix
    return {
        "prepend": {"PYTHONPATH": os.pathsep.join(pp),
                    "LD_LIBRARY_PATH": os.pathsep.join(ld + [f"{prefix}/lib"])},
        "set": {"AMENT_PREFIX_PATH": os.pathsep.join(ament + [prefix])},
    }  # fmt: skip


#: the lock files of the slots this process holds (open for its lifetime: the lock is the
#: open file, and the kernel drops it when the process ends, however it ends)
_HELD_SLOTS: dict[str, tuple[int, object]] = {}


def claim_slot(group: str, slots: int) -> int:
    """A slot in ``0 .. slots - 1`` of ``group`` that no other live process holds, kept for
    this process's lifetime (the same answer on every call), so two test sessions or two
    commands running at once get different ROS domains. Each slot is an exclusive ``flock``
    on a file in the temp folder; the search starts at pid % slots. With every slot held the
    answer is pid % slots, as before there were locks, and a shared domain is possible."""
    import fcntl

    if group in _HELD_SLOTS:
        return _HELD_SLOTS[group][0]
    start = os.getpid() % slots
    for k in range(slots):
        slot = (start + k) % slots
        handle = open(Path(tempfile.gettempdir()) / f"bidex_slot_{group}_{slot}.lock", "a")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        _HELD_SLOTS[group] = (slot, handle)
        return slot
    return start


def content_named_file(stem: str, suffix: str, text: str) -> Path:
    """``text`` written (once, atomically) to a temp file named by its content: every process
    that needs the same text shares one file, and none sees a half-written one."""
    digest = hashlib.sha1(text.encode()).hexdigest()[:10]
    path = Path(tempfile.gettempdir()) / f"{stem}_{digest}{suffix}"
    if not path.is_file() or path.read_text() != text:
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


#: where Fast DDS keeps its shared-memory segments and ports (one file each, and a lock file)
SHM_DIR = Path("/dev/shm")


def remove_stale_shm(shm_dir: str | os.PathLike = SHM_DIR, dry_run: bool = False
                     ) -> tuple[int, int]:  # fmt: skip
    """Remove Fast DDS shared-memory files whose owner process is gone: (files, bytes).

    Every participant maps a segment of :data:`SHM_SEGMENT_BYTES` and listens on shared-memory
    ports, each a file in ``/dev/shm`` beside a ``<name>_el`` file its owner holds an exclusive
    lock on while it lives. A process killed without goodbye (a node the launcher respawns, a
    test that kills one) leaves both behind, and /dev/shm is memory: 839 of them held 13 GB of
    this machine's 24 GB. A lock file that can be locked has no owner: its files go (with a
    port's ``_sl`` lock and ``sem.<name>_mutex``). Files of live processes stay."""
    import fcntl

    root = Path(shm_dir)
    if not root.is_dir():
        return 0, 0
    files = size = 0
    for lock in sorted(root.glob("fastrtps_*_el")):
        base = lock.name[: -len("_el")]
        try:
            fd = os.open(lock, os.O_RDWR)
        except OSError:
            continue
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # held: its owner is alive
            for path in (root / base, root / f"{base}_sl", root / f"sem.{base}_mutex", lock):
                try:
                    n = path.stat().st_size
                    if not dry_run:
                        path.unlink()
                except OSError:
                    continue
                files, size = files + 1, size + n
        finally:
            os.close(fd)
    return files, size


def fastdds_profile_path() -> Path:
    """:data:`FASTDDS_PROFILE` in a content-named temp file."""
    return content_named_file("bidex_fastdds", ".xml", FASTDDS_PROFILE)


def is_loopback_profile(path: str | os.PathLike | None) -> bool:
    """Whether ``path`` is this project's loopback-only Fast DDS profile (its transport id)."""
    if not path:
        return False
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError):
        return False
    return (f"<transport_id>{LOOPBACK_TRANSPORT_ID}</transport_id>" in text
            and "<useBuiltinTransports>false</useBuiltinTransports>" in text)  # fmt: skip


def discovery_range(profile: str | os.PathLike | None) -> str:
    """``ROS_AUTOMATIC_DISCOVERY_RANGE`` for a process with Fast DDS profile ``profile``.

    ``LOCALHOST`` keeps discovery on loopback, but rmw_fastrtps then adds a UDP transport of
    its own without an interface allow-list, whose sockets bind 0.0.0.0 and the outward
    interface's address (found with ``ss -uanp``). With this project's profile, which allows
    only 127.0.0.1 (and shared memory) and discovers through loopback initial peers with no
    multicast, ``SYSTEM_DEFAULT`` tells rmw to leave the profile's transports alone: nothing
    is bound beyond loopback. Any other profile (or none): ``LOCALHOST``."""
    return "SYSTEM_DEFAULT" if is_loopback_profile(profile) else "LOCALHOST"


def _prepend(value: str, old: str | None) -> str:
    parts = [p for p in value.split(os.pathsep) if p]
    rest = [p for p in (old or "").split(os.pathsep) if p and p not in parts]
    return os.pathsep.join(parts + rest)


def ros_env(
    domain_id: int | None = None,
    base_env: Mapping[str, str] | None = None,
    install: str | Path = INSTALL,
) -> dict[str, str]:
    """The environment for a ROS child process (see the module docstring)."""
    env = dict(os.environ if base_env is None else base_env)
    spec = env_spec(install)
    for key, value in spec["prepend"].items():
        env[key] = _prepend(value, env.get(key))
    env.update(spec["set"])
    env["PYTHONPATH"] = _prepend(str(ROOT), env.get("PYTHONPATH"))
    env.pop("ROS_STATIC_PEERS", None)
    env.pop("ROS_LOCALHOST_ONLY", None)  # deprecated in Jazzy; the range above replaces it
    env["ROS_DOMAIN_ID"] = str(
        default_domain_id(env) if domain_id is None else check_domain_id(domain_id)
    )
    if not env.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(fastdds_profile_path())
    # Fast DDS 2 reads the first name, Fast DDS 3 the second: both name the same file
    env["FASTDDS_DEFAULT_PROFILES_FILE"] = env["FASTRTPS_DEFAULT_PROFILES_FILE"]
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = discovery_range(env["FASTRTPS_DEFAULT_PROFILES_FILE"])
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("MUJOCO_GL", "egl")
    env.pop("_ROS_WHEELS_BOOTSTRAP_COMPLETE", None)
    return env


def python_executable() -> str:
    """The interpreter that runs the nodes: this one (the project venv)."""
    return sys.executable


def _main(argv: list[str] | None = None) -> int:
    """``python -m bidex.ros_env [DOMAIN]``: print ``export`` lines for a shell."""
    import shlex

    args = sys.argv[1:] if argv is None else argv
    env = ros_env(int(args[0]) if args else None)
    keys = ("PYTHONPATH", "LD_LIBRARY_PATH", "AMENT_PREFIX_PATH",
            "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
            "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")  # fmt: skip
    for k in keys:
        print(f"export {k}={shlex.quote(env[k])}")
    print("unset ROS_STATIC_PEERS ROS_LOCALHOST_ONLY _ROS_WHEELS_BOOTSTRAP_COMPLETE")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
