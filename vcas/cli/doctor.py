"""``vcas doctor``: check that this machine has what a V-CAS deployment needs.

    vcas doctor [--config FILE] [--camera-timeout-s S]

One line per check, a fix for every failure, exit status 1 if any check failed, never a
traceback::

    [ OK ] config: /etc/vcas/jetson-orin-nano.toml
    [FAIL] gpio: /dev/gpiochip0 not found -> fix: run on the Jetson (JetPack 6) ...
    [SKIP] pwm: backend 'sim' drives no pin

Checks, in order: the config file (every section builds), GPIO access (/dev/gpiochip0 and the
gpio group), the PWM pin (pwmchip of the pin's controller present, Jetson.GPIO imports), the
CAN link (exists, up, bitrate from ``ip -details -json link show``), the DBC ([can] dbc_path or
the packaged one: loads strictly, has every message and signal we send), each configured camera
(opened with OpenCV and one frame read, with a timeout), the model files of the detector spec,
and CUDA (torch.cuda, else nvidia-smi or the Jetson GPU device nodes).

Paths are taken from a :class:`Machine` so tests can point them at a fake tree.
"""
from __future__ import annotations

import argparse
import dataclasses
import grp
import importlib
import importlib.util
import os
import pwd
import shutil
import subprocess
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from vcas.errors import ConfigError, UserError

__all__ = ["CheckResult", "Machine", "add_subparser", "handler", "run_checks"]

PROG = "vcas doctor"
JETSON_IO = "sudo /opt/nvidia/jetson-io/jetson-io.py"


@dataclass(frozen=True, slots=True)
class CheckResult:
    status: str  # "OK" | "FAIL" | "SKIP"
    name: str
    detail: str
    fix: str = ""

    def line(self) -> str:
        tag = {"OK": "[ OK ]", "FAIL": "[FAIL]", "SKIP": "[SKIP]"}[self.status]
        text = f"{tag} {self.name}: {self.detail}"
        return f"{text} -> fix: {self.fix}" if self.status == "FAIL" and self.fix else text


def ok(name, detail):
    return CheckResult("OK", name, detail)


def fail(name, detail, fix):
    return CheckResult("FAIL", name, detail, fix)


def skip(name, detail):
    return CheckResult("SKIP", name, detail)


@dataclass(frozen=True, slots=True)
class Machine:
    """Where the checks look (the real machine by default)."""

    dev: Path = Path("/dev")
    sys_class: Path = Path("/sys/class")
    ip_cmd: str | None = "ip"
    nvidia_smi: str | None = "nvidia-smi"
    check_torch: bool = True
    camera_timeout_s: float = 3.0
    capture_factory: Callable | None = None  # cv2.VideoCapture-like; None -> cv2.VideoCapture


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except Exception:  # noqa: BLE001 - a spec-less module in sys.modules, a parent that raises
        return name in __import__("sys").modules


def _user() -> str:
    try:
        return pwd.getpwuid(os.geteuid()).pw_name
    except KeyError:
        return str(os.geteuid())


def _in_group(name: str) -> bool:
    try:
        gid = grp.getgrnam(name).gr_gid
    except KeyError:
        return False
    return gid in os.getgroups() or gid == os.getegid()


# -- checks --------------------------------------------------------------------------------
def check_gpio(m: Machine) -> CheckResult:
    chip = m.dev / "gpiochip0"
    if not chip.exists():
        return fail("gpio", f"{chip} not found",
                    "run on the Jetson (JetPack 6); the 40-pin header is /dev/gpiochip0 there")
    group_fix = (f"sudo groupadd -f -r gpio && sudo usermod -aG gpio {_user()}, install "
                 "Jetson.GPIO's udev rule (99-gpio.rules, see README section 'Deploy to a Jetson'), log in again")
    if not os.access(chip, os.R_OK | os.W_OK):
        return fail("gpio", f"no read/write access to {chip} for user {_user()}", group_fix)
    if os.geteuid() != 0 and not _in_group("gpio"):
        return fail("gpio", f"{chip} accessible, but user {_user()} is not in group gpio", group_fix)
    return ok("gpio", f"{chip} accessible to {_user()}")


def _pwm_chip_of(sys_class: Path, controller: str) -> Path | None:
    for chip in sorted((sys_class / "pwm").glob("pwmchip*")):
        try:
            target = os.path.realpath(chip / "device")
        except OSError:
            continue
        if controller in target or controller in os.path.realpath(chip):
            return chip
    return None


def check_pwm(pwm_cfg, m: Machine) -> CheckResult:
    from actuation.pwm import ORIN_NANO_PWM_PINS

    name = "pwm"
    if pwm_cfg.backend == "sim":
        return skip(name, "backend 'sim' drives no pin (set [pwm] backend = \"jetson\" on the car)")
    if pwm_cfg.backend == "sysfs":
        chip = Path(pwm_cfg.sysfs_root) / f"pwmchip{pwm_cfg.chip}"
        if not chip.is_dir():
            return fail(name, f"{chip} not found", f"{JETSON_IO} (enable pwm on the pin), reboot, "
                        "or set [pwm] chip to one of " + (", ".join(
                            p.name for p in sorted(Path(pwm_cfg.sysfs_root).glob("pwmchip*"))) or "none"))
        if not os.access(chip / "export", os.W_OK):
            return fail(name, f"{chip}/export not writable by {_user()}",
                        "add a udev rule giving group gpio write access to /sys/class/pwm (README section 'Deploy to a Jetson')")
        return ok(name, f"sysfs {chip} channel {pwm_cfg.channel} @ {pwm_cfg.frequency_hz:g} Hz")
    # jetson
    controller = ORIN_NANO_PWM_PINS[pwm_cfg.pin]
    chip = _pwm_chip_of(m.sys_class, controller)
    if chip is None:
        return fail(name, f"BOARD pin {pwm_cfg.pin}: no pwmchip for {controller} under {m.sys_class / 'pwm'}",
                    f"{JETSON_IO}, enable pwm on pin {pwm_cfg.pin}, save and reboot")
    if not _importable("Jetson.GPIO"):
        return fail(name, f"BOARD pin {pwm_cfg.pin} ({controller} = {chip.name}) present, "
                    "but Jetson.GPIO is not installed", "pip install -e '.[jetson]'")
    try:  # import it as the gateway will: its board detection and permission checks run here
        importlib.import_module("Jetson.GPIO")
    except Exception as exc:  # noqa: BLE001 - RuntimeError, or a bare Exception for the model
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        return fail(name, f"Jetson.GPIO does not start here: {first}",
                    f"run on the Jetson as a member of group gpio (udev rule, README 'Deploy to "
                    f"a Jetson'), or set [pwm] backend = \"sim\" off the car")
    return ok(name, f"BOARD pin {pwm_cfg.pin} -> {controller} ({chip.name}) @ {pwm_cfg.frequency_hz:g} Hz")


def check_can(can_cfg, m: Machine) -> CheckResult:
    from actuation.supervisor import can_link

    name = "can"
    iface = can_cfg.interface or os.environ.get("CAN_INTERFACE")
    channel = can_cfg.channel or os.environ.get("CAN_CHANNEL")
    if not iface:
        return fail(name, "no CAN interface configured",
                    "set [can] interface = \"socketcan\" and channel = \"can0\" in the config")
    if iface != "socketcan":
        return skip(name, f"interface '{iface}' (channel {channel}): only socketcan links are checked")
    if not channel:
        return fail(name, "socketcan without a channel", "set [can] channel = \"can0\"")
    vcan = channel.startswith("vcan")
    setup = f"sudo deploy/setup-can.sh {'--vcan ' + channel if vcan else channel}"
    link = can_link(channel, m.sys_class / "net", m.ip_cmd)
    if not link.exists:
        hint = "" if vcan else " (on-chip CAN: sudo modprobe mttcan; USB adapter: plug it in)"
        return fail(name, f"{channel} does not exist", setup + hint)
    if not link.up:
        return fail(name, f"{channel} is down (operstate {link.operstate or '?'})", setup)
    if link.kind == "vcan" or vcan:
        return ok(name, f"{channel} up (virtual CAN, no bitrate)")
    if link.bitrate_bps is None:
        return ok(name, f"{channel} up (bitrate unknown: `ip -details link show {channel}` gave none)")
    if link.bitrate_bps != can_cfg.bitrate_bps:
        return fail(name, f"{channel} up at {link.bitrate_bps} bit/s, config says {can_cfg.bitrate_bps}",
                    f"sudo deploy/setup-can.sh {channel} --bitrate {can_cfg.bitrate_bps}")
    state = f", {link.can_state}" if link.can_state else ""
    if link.can_state in ("BUS-OFF", "STOPPED"):
        return fail(name, f"{channel} up at {link.bitrate_bps} bit/s but {link.can_state}",
                    "check wiring and 120 ohm termination, then " + setup)
    return ok(name, f"{channel} up at {link.bitrate_bps} bit/s{state}")


def check_dbc(can_cfg) -> CheckResult:
    """The DBC the gateway will load ([can] dbc_path, else the packaged one) and its contract."""
    from dbc import DBC_PATH, ContractError, load_database

    path = can_cfg.dbc_path or str(DBC_PATH)
    try:
        db = load_database(can_cfg.dbc_path)
    except ContractError as exc:
        return fail("dbc", str(exc).splitlines()[0],
                    "point [can] dbc_path at a DBC with every VCAS message and signal, or remove "
                    "it to use the packaged dbc/vcas.dbc")
    return ok("dbc", f"{path} ({len(db.messages)} messages, contract and E2E attributes present)")


def check_secoc_key(can_cfg) -> CheckResult:
    """[can] secoc_key_file: a key file readable by its owner only (dbc.secoc.load_key_file)."""
    path = getattr(can_cfg, "secoc_key_file", None)
    if not path:
        return skip("secoc", "no [can] secoc_key_file (SecOC off)")
    from dbc.secoc import KeyFileError, load_key_file

    try:
        ring = load_key_file(path)
    except KeyFileError as exc:
        return fail("secoc", str(exc).splitlines()[0],
                    "the key must be a file only the vcas user can read; `vcas keys new "
                    "--out-dir DIR` provisions a new pair")
    return ok("secoc", f"{path} (key id {ring.current.key_id}, mode 0600)")


def _open_camera(factory, arg, timeout_s: float) -> tuple[str, str]:
    """('ok', 'WxH') | ('fail', why), never blocking longer than ``timeout_s``."""
    result: list[tuple[str, str]] = []

    def worker() -> None:
        cap = None
        try:
            cap = factory(arg)
            if not cap.isOpened():
                result.append(("fail", "cannot open"))
                return
            good, frame = cap.read()
            if not good or frame is None:
                result.append(("fail", "opened but no frame"))
                return
            result.append(("ok", f"{frame.shape[1]}x{frame.shape[0]}"))
        except Exception as exc:  # noqa: BLE001 - a driver error is a check result
            result.append(("fail", f"{type(exc).__name__}: {exc}"))
        finally:
            if cap is not None:
                try:
                    cap.release()
                except Exception:  # noqa: BLE001
                    pass

    t = threading.Thread(target=worker, daemon=True)  # a hung driver cannot hang the doctor
    t.start()
    t.join(timeout_s)
    return result[0] if result else ("fail", f"no frame within {timeout_s:g} s")


def check_cameras(cam_cfg, m: Machine) -> list[CheckResult]:
    from vcas.ingest import classify_source

    sources = tuple(getattr(cam_cfg, "sources", ()) or ())
    if not sources:
        return [skip("cameras", "no [cameras] sources configured (vcas run --source gives them)")]
    names = tuple(getattr(cam_cfg, "names", ()) or ())
    factory = m.capture_factory
    if factory is None:
        os.environ.setdefault("OPENCV_LOG_LEVEL", "OFF")  # our line says it; no driver spam
        import cv2

        factory = cv2.VideoCapture
    out = []
    for i, src in enumerate(sources):
        name = f"camera {names[i] if i < len(names) else i}"
        kind, arg = classify_source(src)
        if kind == "device" and not (m.dev / f"video{arg}").exists():
            out.append(fail(name, f"{src}: {m.dev / f'video{arg}'} not found",
                            "plug the camera in; `v4l2-ctl --list-devices` shows the index"))
            continue
        if kind == "file" and str(arg).startswith("/dev/") and not Path(arg).exists():
            out.append(fail(name, f"{src} not found", "plug the camera in; `v4l2-ctl --list-devices`"))
            continue
        if kind == "file" and not str(arg).startswith("/dev/") and not Path(arg).is_file():
            out.append(fail(name, f"file {src} not found", "fix [cameras] sources"))
            continue
        status, detail = _open_camera(factory, arg, m.camera_timeout_s)
        if status == "ok":
            out.append(ok(name, f"{src} ({kind}) delivers {detail}"))
        else:
            fix = ("add the user to group video (SupplementaryGroups=video in the unit); check "
                   "`v4l2-ctl --list-devices`" if kind in ("device", "file")
                   else "check the URL / pipeline with gst-launch-1.0 or ffplay")
            out.append(fail(name, f"{src} ({kind}): {detail}", fix))
    return out


def check_model(det_cfg) -> CheckResult:
    name = "model"
    spec = str(getattr(det_cfg, "spec", "none") or "none").strip()
    kind, _, arg = spec.partition(":")
    if kind == "none":
        return skip(name, "detector spec 'none' (set [detector] spec = \"rtdetr:DIR\" or \"onnx:FILE\")")
    p = Path(arg).expanduser()
    if kind == "rtdetr":
        if not p.is_dir():
            return fail(name, f"model directory {p} not found",
                        "copy the fine-tuned RT-DETR checkpoint (save_pretrained directory) there")
        if not (p / "config.json").is_file():
            return fail(name, f"{p}/config.json missing", "use a save_pretrained() directory (config.json + weights)")
        weights = [w.name for w in p.glob("*.safetensors")] + [w.name for w in p.glob("pytorch_model*.bin")]
        if not weights:
            return fail(name, f"{p} has config.json but no weights (*.safetensors)",
                        "copy model.safetensors from the training run")
        return ok(name, f"rtdetr {p} (config.json, {', '.join(sorted(weights))})")
    if kind in ("onnx", "yolox", "replay"):
        if not p.is_file():
            return fail(name, f"{kind} file {p} not found",
                        "export the model (README section 'Deploy to a Jetson') or fix [detector] spec")
        return ok(name, f"{kind} {p} ({p.stat().st_size / 1e6:.1f} MB)")
    return fail(name, f"unknown detector spec '{spec}'", "use rtdetr:DIR, onnx:FILE, yolox:FILE, replay:FILE or none")


def check_cuda(m: Machine) -> CheckResult:
    name = "cuda"
    if m.check_torch and _importable("torch"):
        try:
            torch = importlib.import_module("torch")
            if torch.cuda.is_available():
                return ok(name, f"torch {torch.__version__} sees {torch.cuda.get_device_name(0)}")
            return fail(name, f"torch {torch.__version__} is installed but torch.cuda.is_available() is False",
                        "on a Jetson install NVIDIA's JetPack 6 torch wheel (PyPI's aarch64 torch is "
                        "CPU-only); check `sudo tegrastats` / that the user is in group video")
        except Exception as exc:  # noqa: BLE001 - a broken torch install is a check result
            return fail(name, f"importing torch failed: {type(exc).__name__}: {exc}",
                        "reinstall NVIDIA's torch wheel for this JetPack")
    smi = shutil.which(m.nvidia_smi) if m.nvidia_smi else None
    if smi:
        try:
            out = subprocess.run([smi, "-L"], capture_output=True, text=True, timeout=5, check=False)
            if out.returncode == 0 and out.stdout.strip():
                return ok(name, f"nvidia-smi: {out.stdout.strip().splitlines()[0]} (torch not installed)")
        except (OSError, subprocess.SubprocessError):
            pass
    nodes = sorted(str(p) for p in list(m.dev.glob("nvhost-*")) + list(m.dev.glob("nvgpu")) +
                   list(m.dev.glob("nvidia0")))
    if nodes:
        return ok(name, f"GPU device nodes present ({nodes[0]}, ...); torch not installed")
    return fail(name, "no CUDA device (no torch with CUDA, no nvidia-smi, no /dev/nvhost-* or /dev/nvidia0)",
                "run on the Jetson with JetPack 6 and NVIDIA's torch wheel")


# -- driver ----------------------------------------------------------------------------------
def _section(app_config, name: str):
    """The built section, or the ConfigError explaining why it does not build."""
    try:
        return getattr(app_config, name), None
    except UserError as exc:
        return None, str(exc).splitlines()[0]
    except Exception as exc:  # noqa: BLE001 - another area's section class is broken
        return None, f"[{name}] cannot be built: {type(exc).__name__}: {exc}"


def run_checks(config_path: str | None, machine: Machine = Machine()) -> list[CheckResult]:
    from vcas.config import SECTIONS, AppConfig, load_app_config

    results: list[CheckResult] = []
    app = AppConfig()
    if config_path is None:
        results.append(skip("config", "no --config given: checking the built-in defaults"))
    else:
        try:
            app = load_app_config(config_path, validate=False)
        except ConfigError as exc:
            results.append(fail("config", str(exc).splitlines()[0],
                                "fix the file (keys are the dataclass fields in the README)"))
        else:
            bad = [err for name in SECTIONS for _, err in [_section(app, name)] if err]
            if bad:
                results.append(fail("config", f"{bad[0]}" + (f" (+{len(bad) - 1} more)" if len(bad) > 1 else ""),
                                    "fix the key named there"))
            else:
                results.append(ok("config", f"{config_path} ({len(SECTIONS)} sections build)"))

    def needs(section: str, check, *args):
        value, err = _section(app, section)
        if err:
            return [skip(check.__name__.removeprefix("check_"), f"config section [{section}] invalid")]
        res = check(value, *args)
        return res if isinstance(res, list) else [res]

    steps: list[Callable[[], list[CheckResult]]] = [
        lambda: [check_gpio(machine)],
        lambda: needs("pwm", check_pwm, machine),
        lambda: needs("can", check_can, machine),
        lambda: needs("can", check_dbc),
        lambda: needs("can", check_secoc_key),
        lambda: needs("cameras", check_cameras, machine),
        lambda: needs("detector", check_model),
        lambda: [check_cuda(machine)],
    ]
    names = ("gpio", "pwm", "can", "dbc", "secoc", "cameras", "model", "cuda")
    for name, step in zip(names, steps):
        try:
            results.extend(step())
        except Exception as exc:  # noqa: BLE001 - the doctor reports, it never crashes
            results.append(fail(name, f"check crashed: {type(exc).__name__}: {exc}",
                                "report this with the output of `vcas doctor`"))
    return results


def add_subparser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "doctor",
        help="check GPIO, PWM pin, CAN link, cameras, model and CUDA for a deployment",
        description="Check what a V-CAS deployment needs on this machine; one line per check, "
                    "with a fix for every failure. Exit status 1 if any check failed.",
    )
    p.add_argument("--config", metavar="FILE", default=None,
                   help="vcas TOML config (e.g. /etc/vcas/jetson-orin-nano.toml)")
    p.add_argument("--camera-timeout-s", type=float, default=3.0, metavar="S",
                   help="how long to wait for each camera's first frame (default 3)")
    p.set_defaults(func=handler)
    return p


def handler(args: argparse.Namespace) -> int:
    if not args.camera_timeout_s > 0:
        raise UserError("--camera-timeout-s must be > 0")
    machine = dataclasses.replace(Machine(), camera_timeout_s=args.camera_timeout_s)
    results = run_checks(args.config, machine)
    for r in results:
        print(r.line(), flush=True)
    failed = sum(r.status == "FAIL" for r in results)
    passed = sum(r.status == "OK" for r in results)
    skipped = sum(r.status == "SKIP" for r in results)
    print(f"{PROG}: {failed} failed, {passed} ok, {skipped} skipped")
    return 1 if failed else 0
