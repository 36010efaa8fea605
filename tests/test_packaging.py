"""Packaging: what can be checked without a Docker engine.

* The Dockerfile's shape: a slim official Python >= 3.11 base, a non-root USER before the
  ENTRYPOINT, ``vfmav`` as the ENTRYPOINT, a default CMD whose mission is in the image.
* Its install step(s), run for real: the build context (the checkout less .dockerignore) is
  copied to a temporary folder, the Dockerfile's COPY lines are replayed into a stand-in root
  file system there, and each ``RUN pip install`` line is run in a fresh ``python -m venv``
  (pip may reach the package index). The installed ``vfmav`` must then run.
* deploy/vfmav.service: the fields the deployment relies on.

Nothing is written into the checkout: setuptools builds in-tree (build/, *.egg-info), so the
install runs on the copy.
"""

from __future__ import annotations

import configparser
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = ROOT / "Dockerfile"
DOCKERIGNORE = ROOT / ".dockerignore"
UNIT = ROOT / "deploy" / "vfmav.service"
INSTALL_TIMEOUT_S = 900


@dataclass(frozen=True)
class Instruction:
    keyword: str  # upper case
    args: str  # the rest of the (joined) line
    lineno: int


def parse_dockerfile(text: str) -> list[Instruction]:
    """Instructions in order: comments and blank lines dropped, ``\\`` continuations joined."""
    out: list[Instruction] = []
    buf: list[str] = []
    start = 0
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not buf and (not line or line.startswith("#")):
            continue
        if buf and line.startswith("#"):  # a comment inside a continued instruction
            continue
        if not buf:
            start = n
        if line.endswith("\\"):
            buf.append(line[:-1].strip())
            continue
        buf.append(line)
        joined = " ".join(part for part in buf if part)
        buf = []
        keyword, _, args = joined.partition(" ")
        out.append(Instruction(keyword.upper(), args.strip(), start))
    assert not buf, "Dockerfile ends inside a continued line"
    return out


def exec_form(ins: Instruction) -> list[str]:
    """The JSON (exec) form of ENTRYPOINT / CMD: a shell form would break signal delivery."""
    try:
        value = json.loads(ins.args)
    except json.JSONDecodeError:
        pytest.fail(f"Dockerfile:{ins.lineno}: {ins.keyword} must use the JSON exec form")
    assert isinstance(value, list) and all(isinstance(v, str) for v in value), ins
    return value


def split_flags(args: str) -> tuple[dict[str, str], list[str]]:
    """``--chown=a:b src dest`` -> ({'chown': 'a:b'}, ['src', 'dest'])."""
    flags: dict[str, str] = {}
    words = shlex.split(args)
    while words and words[0].startswith("--"):
        name, _, value = words.pop(0)[2:].partition("=")
        flags[name] = value
    return flags, words


@pytest.fixture(scope="module")
def instructions() -> list[Instruction]:
    return parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8"))


def only(instructions: list[Instruction], keyword: str) -> list[Instruction]:
    return [i for i in instructions if i.keyword == keyword]


# --- (a) the Dockerfile's shape -------------------------------------------------------------

BASE_RE = re.compile(
    r"^(?:docker\.io/)?(?:library/)?python:(?P<major>\d+)\.(?P<minor>\d+)(?:\.\d+)?"
    r"-slim(?:-[a-z]+)?(?:@sha256:[0-9a-f]{64})?$"
)


def test_base_image_is_slim_python_311_or_newer(instructions: list[Instruction]) -> None:
    froms = only(instructions, "FROM")
    assert len(froms) == 1, "one stage: the install step the test runs is the image's"
    assert instructions[0].keyword in {"FROM", "ARG"}
    _, words = split_flags(froms[0].args)
    m = BASE_RE.match(words[0])
    assert m, f"base image {words[0]!r} is not an official slim python image"
    assert (int(m["major"]), int(m["minor"])) >= (3, 11), words[0]


def test_runs_as_non_root_user_with_vfmav_entrypoint(instructions: list[Instruction]) -> None:
    keywords = [i.keyword for i in instructions]
    assert keywords.count("USER") >= 1 and keywords.count("ENTRYPOINT") == 1
    entry_at = keywords.index("ENTRYPOINT")
    users = [i for i in instructions[:entry_at] if i.keyword == "USER"]
    assert users, "USER must come before ENTRYPOINT"
    user = users[-1].args.split(":")[0]
    assert user not in {"root", "0", ""}, f"the image runs as {user!r}"
    assert not any(i.keyword == "USER" for i in instructions[entry_at:]), "USER after ENTRYPOINT"
    # The user is created by a RUN line before it is used.
    created = [i for i in instructions if i.keyword == "RUN" and "useradd" in i.args]
    assert created and user in shlex.split(created[0].args), "the USER is never created"

    entry = exec_form(instructions[entry_at])
    assert entry == ["vfmav"], entry
    assert not only(instructions, "HEALTHCHECK"), "no HEALTHCHECK: it would need a network"


def test_default_cmd_is_the_lockstep_demo(instructions: list[Instruction]) -> None:
    cmds = only(instructions, "CMD")
    assert len(cmds) == 1
    cmd = exec_form(cmds[0])
    assert cmd[:2] == ["demo", "configs/paper_path_following.yaml"], cmd
    assert "--lockstep" in cmd
    out = PurePosixPath(cmd[cmd.index("--out") + 1])
    user = only(instructions, "USER")[-1].args.split(":")[0]
    assert out.is_absolute() and out.is_relative_to(f"/home/{user}"), out


def test_install_steps_are_plain(instructions: list[Instruction]) -> None:
    steps = pip_install_steps(instructions)
    assert steps, "no `RUN pip install` line"
    for ins in steps:
        lexer = shlex.shlex(ins.args, posix=True, punctuation_chars=True)
        operators = [t for t in lexer if t and set(t) <= set(";&|<>()")]
        assert not operators and not set(ins.args) & set("$`"), f"Dockerfile:{ins.lineno}: {ins}"
        words = shlex.split(ins.args)
        assert "--no-cache-dir" in words, ins
        targets = [w for w in words[words.index("install") + 1 :] if not w.startswith("-")]
        assert any(t.endswith("[plot]") for t in targets), f"no `plot` extra: {ins.args}"
        assert not any("test" in t for t in targets), f"test extras in the image: {ins.args}"


# --- (b) the install step, run for real in a fresh venv -------------------------------------


def is_pip_step(ins: Instruction) -> bool:
    return ins.keyword == "RUN" and re.search(r"\bpip\b", ins.args) is not None


def pip_install_steps(instructions: list[Instruction]) -> list[Instruction]:
    return [i for i in instructions if is_pip_step(i)]


def _ignore_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern (``*``, ``?``, ``**/``) as a regex over a context-relative path."""
    pat = pattern.strip().lstrip("/").rstrip("/")
    assert not set(pat) & set("[]{}\\"), f".dockerignore: unsupported pattern {pattern!r}"
    rx = ""
    i = 0
    while i < len(pat):
        if pat.startswith("**/", i):
            rx, i = rx + "(?:.*/)?", i + 3
        elif pat.startswith("**", i):
            rx, i = rx + ".*", i + 2
        elif pat[i] == "*":
            rx, i = rx + "[^/]*", i + 1
        elif pat[i] == "?":
            rx, i = rx + "[^/]", i + 1
        else:
            rx, i = rx + re.escape(pat[i]), i + 1
    return re.compile(rx + r"\Z")


def dockerignore() -> list[tuple[bool, re.Pattern[str]]]:
    """(is_exception, regex) in file order; the last match decides, as in Docker."""
    rules: list[tuple[bool, re.Pattern[str]]] = []
    for raw in DOCKERIGNORE.read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        rules.append((negate, _ignore_regex(line[1:] if negate else line)))
    return rules


def context_ignore(root: Path) -> Callable[[str, list[str]], set[str]]:
    rules = dockerignore()

    def ignored(rel: str) -> bool:
        verdict = False
        for negate, rx in rules:
            if rx.match(rel):
                verdict = not negate
        return verdict

    def ignore(directory: str, names: list[str]) -> set[str]:
        base = Path(directory).relative_to(root).as_posix()
        prefix = "" if base == "." else base + "/"
        return {name for name in names if ignored(prefix + name)}

    return ignore


def test_dockerignore_keeps_the_context_small() -> None:
    ignore = context_ignore(ROOT)
    names = [".git", ".venv", "out", "build", "vfmav.egg-info", "__pycache__", "vfmav"]
    names += ["pyproject.toml", "README.md", "configs", "sitl"]
    dropped = ignore(str(ROOT), names)
    assert {".git", ".venv", "out", "build", "vfmav.egg-info", "__pycache__"} <= dropped
    assert not dropped & {"vfmav", "sitl", "pyproject.toml", "README.md", "configs"}
    assert "__pycache__" in ignore(str(ROOT / "vfmav"), ["__pycache__", "cli.py"])


class Image:
    """The Dockerfile replayed on this machine: COPY into a stand-in root, RUN pip in a venv."""

    def __init__(self, tmp: Path) -> None:
        self.context = tmp / "context"
        self.rootfs = tmp / "rootfs"
        self.venv = tmp / "venv"
        self.workdir = PurePosixPath("/")
        self.pip_runs: list[list[str]] = []

    def host(self, container_path: PurePosixPath | str) -> Path:
        p = self.workdir / PurePosixPath(container_path)  # an absolute path replaces workdir
        return self.rootfs.joinpath(*p.parts[1:])

    def copy(self, ins: Instruction) -> None:
        flags, words = split_flags(ins.args)
        assert "from" not in flags, f"Dockerfile:{ins.lineno}: multi-stage COPY not replayed"
        *sources, dest = words
        assert sources and not any(set(s) & set("*?[") for s in sources), ins
        into_dir = dest.endswith("/") or len(sources) > 1
        for src in sources:
            origin = self.context / src
            assert origin.exists(), f"Dockerfile:{ins.lineno}: {src} not in the build context"
            target = self.host(dest)
            if origin.is_dir():  # Docker copies a folder's contents, not the folder
                shutil.copytree(origin, target, dirs_exist_ok=True)
            else:
                if into_dir or target.is_dir():
                    target = target / origin.name
                target.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(origin, target)

    def translate(self, ins: Instruction) -> list[str]:
        words = shlex.split(ins.args)
        py = str(self.venv / "bin" / "python")
        if re.fullmatch(r"pip(3(\.\d+)?)?", words[0]):
            argv = [py, "-m", "pip", *words[1:]]
        elif re.fullmatch(r"python(3(\.\d+)?)?", words[0]) and words[1:3] == ["-m", "pip"]:
            argv = [py, *words[1:]]
        else:
            pytest.fail(f"Dockerfile:{ins.lineno}: cannot replay {ins.args!r}")
        for k, word in enumerate(argv[1:], start=1):
            if word.startswith("/"):  # a path in the image, e.g. "/src[plot]"
                path, bracket, extras = word.partition("[")
                argv[k] = str(self.host(path)) + bracket + extras
        return argv

    def build(self) -> None:
        shutil.copytree(ROOT, self.context, ignore=context_ignore(ROOT), symlinks=True)
        self.rootfs.mkdir()
        subprocess.run([sys.executable, "-m", "venv", str(self.venv)], check=True)
        env = clean_env()
        for ins in parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8")):
            if ins.keyword == "WORKDIR":
                self.workdir = self.workdir / ins.args
                self.host(self.workdir).mkdir(parents=True, exist_ok=True)
            elif ins.keyword == "COPY":
                self.copy(ins)
            elif ins.keyword == "ADD":
                pytest.fail(f"Dockerfile:{ins.lineno}: use COPY, not ADD")
            elif is_pip_step(ins):
                argv = self.translate(ins)
                self.pip_runs.append(argv)
                done = subprocess.run(
                    argv,
                    cwd=self.host(self.workdir),
                    env=env,
                    capture_output=True,
                    text=True,
                    timeout=INSTALL_TIMEOUT_S,
                )
                assert done.returncode == 0, f"{argv} failed:\n{done.stdout}\n{done.stderr}"


def clean_env() -> dict[str, str]:
    """This process's environment without the dev venv's traces (so nothing leaks in)."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in {"VIRTUAL_ENV", "PYTHONPATH", "PYTHONHOME", "PYTHONUSERBASE"}
    }
    dev_bin = str(Path(sys.prefix) / "bin")
    env["PATH"] = os.pathsep.join(
        p for p in env.get("PATH", "").split(os.pathsep) if p and p != dev_bin
    )
    env["PYTHONNOUSERSITE"] = "1"
    return env


@pytest.fixture(scope="module")
def image(tmp_path_factory: pytest.TempPathFactory) -> Image:
    img = Image(tmp_path_factory.mktemp("image"))
    img.build()
    return img


def run_installed(image: Image, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(image.venv / "bin" / "vfmav"), *args],
        cwd=cwd,
        env=clean_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_install_step_runs_in_a_fresh_venv(image: Image, tmp_path: Path) -> None:
    assert image.pip_runs, "the Dockerfile's pip install step was never reached"
    version = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"][
        "version"
    ]
    done = run_installed(image, "--version", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    assert version in done.stdout + done.stderr

    # The package came from the venv, not from the checkout or the dev venv.
    where = subprocess.run(
        [str(image.venv / "bin" / "python"), "-c", "import vfmav, sys; print(vfmav.__file__)"],
        cwd=tmp_path,
        env=clean_env(),
        capture_output=True,
        text=True,
        check=True,
    )
    assert Path(where.stdout.strip()).is_relative_to(image.venv), where.stdout


def test_serial_links_work_in_the_image(image: Image, tmp_path: Path) -> None:
    """The unit and `docker run --device` connect over serial: pymavlink needs pyserial."""
    done = subprocess.run(
        [str(image.venv / "bin" / "python"), "-c", "import serial; print(serial.__version__)"],
        cwd=tmp_path,
        env=clean_env(),
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, f"pyserial is not installed:\n{done.stderr}"


def test_installed_vfmav_flies_a_mission(image: Image, tmp_path: Path) -> None:
    mission = ROOT / "configs" / "paper_line.yaml"
    done = run_installed(
        image, "sim", str(mission), "--set", "sim.duration_s=2", "--json", cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    metrics = json.loads(done.stdout)
    assert "max_cross_track_m" in metrics, metrics


def test_plot_extra_is_installed(image: Image, tmp_path: Path) -> None:
    """The image's `--out` writes plots: matplotlib came with the `plot` extra."""
    mission = ROOT / "configs" / "paper_line.yaml"
    out = tmp_path / "out"
    done = run_installed(
        image, "sim", str(mission), "--set", "sim.duration_s=2", "--out", str(out), cwd=tmp_path
    )
    assert done.returncode == 0, done.stderr
    assert list(out.glob("*.png")), f"no plot written:\n{done.stderr}"


def test_default_cmd_finds_its_mission_in_the_image(image: Image) -> None:
    cmd = exec_form(only(parse_dockerfile(DOCKERFILE.read_text(encoding="utf-8")), "CMD")[0])
    assert image.host(cmd[1]).is_file(), f"{cmd[1]} is not in the image's WORKDIR {image.workdir}"


# --- (c) the example systemd unit -----------------------------------------------------------


@pytest.fixture(scope="module")
def unit() -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None, comment_prefixes=("#", ";"))
    cp.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    cp.read_string(UNIT.read_text(encoding="utf-8"), source=str(UNIT))
    return cp


def test_unit_runs_vfmav_as_a_service(unit: configparser.ConfigParser) -> None:
    service = unit["Service"]
    assert service.get("Restart") == "on-failure"
    assert service.get("RestartSec")
    assert unit["Unit"].get("StartLimitBurst") and unit["Unit"].get("StartLimitIntervalSec")
    assert service.get("User") not in {None, "", "root", "0"}
    assert "dialout" in service.get("SupplementaryGroups", "").split()
    exec_start = shlex.split(service["ExecStart"])
    assert exec_start[0].endswith("/bin/vfmav") and exec_start[1] == "run", exec_start
    assert "--connect" in exec_start
    assert service.get("KillSignal") == "SIGTERM"
    assert service.get("TimeoutStopSec")
    assert unit["Install"].get("WantedBy") == "multi-user.target"


def test_unit_is_hardened(unit: configparser.ConfigParser) -> None:
    service = unit["Service"]
    for key, value in {
        "NoNewPrivileges": "yes",
        "ProtectSystem": "strict",
        "ProtectHome": "yes",
        "PrivateTmp": "yes",
    }.items():
        assert service.get(key) == value, key
    assert "/var/log/vfmav" in service.get("ReadWritePaths", "").split()
    port = shlex.split(service["ExecStart"])[-1].split(",")[0]
    assert service.get("DeviceAllow", "").split()[0] == port, "DeviceAllow must name the port"
