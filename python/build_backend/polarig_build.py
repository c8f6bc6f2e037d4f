"""A PEP 517/660 build backend for the polarig package, standard library only.

It zips polarig/*.py into a pure-Python wheel (or an sdist), with the
metadata taken from pyproject.toml's [project] table. Nothing is compiled and
nothing is downloaded.
"""

import base64
import hashlib
import io
import os
import re
import tarfile
import zipfile

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_PACKAGE = "polarig"


def _project():
    with open(os.path.join(_ROOT, "pyproject.toml"), "rb") as f:
        raw = f.read()
    try:
        import tomllib  # Python 3.11+
        return tomllib.loads(raw.decode("utf-8"))["project"]
    except ImportError:  # 3.9, 3.10: the few plain "key = value" lines we use
        text = raw.decode("utf-8").split("[project]", 1)[1]
        return {k: v for k, v in re.findall(r'^([\w-]+)\s*=\s*"([^"]*)"', text, re.M)}


def _names():
    p = _project()
    return p["name"], p["version"], p


def _metadata():
    name, version, p = _names()
    lines = ["Metadata-Version: 2.1", f"Name: {name}", f"Version: {version}"]
    if p.get("description"):
        lines.append(f"Summary: {p['description']}")
    if p.get("requires-python"):
        lines.append(f"Requires-Python: {p['requires-python']}")
    return "\n".join(lines) + "\n"


def _sources():
    pkg = os.path.join(_ROOT, _PACKAGE)
    for fn in sorted(os.listdir(pkg)):
        if fn.endswith(".py"):
            yield f"{_PACKAGE}/{fn}", os.path.join(pkg, fn)


def _record_line(arcname, data):
    digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
    return f"{arcname},sha256={digest},{len(data)}"


def _write_wheel(wheel_directory, files):
    name, version, _ = _names()
    dist_info = f"{name}-{version}.dist-info"
    files = list(files) + [
        (f"{dist_info}/METADATA", _metadata().encode()),
        (f"{dist_info}/WHEEL", b"Wheel-Version: 1.0\nGenerator: polarig_build\nRoot-Is-Purelib: true\n"
                               b"Tag: py3-none-any\n"),
        (f"{dist_info}/top_level.txt", f"{_PACKAGE}\n".encode()),
    ]
    record = [_record_line(a, d) for a, d in files] + [f"{dist_info}/RECORD,,"]
    files.append((f"{dist_info}/RECORD", ("\n".join(record) + "\n").encode()))
    wheel_name = f"{name}-{version}-py3-none-any.whl"
    with zipfile.ZipFile(os.path.join(wheel_directory, wheel_name), "w", zipfile.ZIP_DEFLATED) as z:
        for arcname, data in files:
            z.writestr(zipfile.ZipInfo(arcname, (2020, 1, 1, 0, 0, 0)), data)
    return wheel_name


def get_requires_for_build_wheel(config_settings=None):
    return []


def get_requires_for_build_sdist(config_settings=None):
    return []


def get_requires_for_build_editable(config_settings=None):
    return []


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    files = []
    for arcname, path in _sources():
        with open(path, "rb") as f:
            files.append((arcname, f.read()))
    return _write_wheel(wheel_directory, files)


def build_editable(wheel_directory, config_settings=None, metadata_directory=None):
    """PEP 660: a wheel whose .pth puts this source tree on sys.path."""
    return _write_wheel(wheel_directory, [(f"__editable__.{_PACKAGE}.pth", (_ROOT + "\n").encode())])


def build_sdist(sdist_directory, config_settings=None):
    name, version, _ = _names()
    base = f"{name}-{version}"
    out = os.path.join(sdist_directory, f"{base}.tar.gz")
    members = [("pyproject.toml", os.path.join(_ROOT, "pyproject.toml")),
               ("build_backend/polarig_build.py", os.path.abspath(__file__))] + list(_sources())
    with tarfile.open(out, "w:gz") as tar:
        for arcname, path in members:
            tar.add(path, arcname=f"{base}/{arcname}")
        pkg_info = _metadata().encode()
        info = tarfile.TarInfo(f"{base}/PKG-INFO")
        info.size = len(pkg_info)
        tar.addfile(info, io.BytesIO(pkg_info))
    return os.path.basename(out)
