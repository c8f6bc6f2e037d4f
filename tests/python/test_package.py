"""`pip install ./python` works with no index at all (the in-tree build
backend needs nothing downloaded), and the installed package is the tree's."""

import os
import subprocess
import sys
import tempfile
import unittest
import zipfile

HERE = os.path.dirname(os.path.abspath(__file__))
PYTHON_DIR = os.path.normpath(os.path.join(HERE, "..", "..", "python"))
sys.path.insert(0, os.path.join(PYTHON_DIR, "build_backend"))

import polarig_build  # noqa: E402


def have_pip() -> bool:
    return subprocess.run([sys.executable, "-m", "pip", "--version"], capture_output=True).returncode == 0


class Package(unittest.TestCase):
    def test_wheel_holds_the_package_and_its_metadata(self):
        with tempfile.TemporaryDirectory() as out:
            name = polarig_build.build_wheel(out)
            self.assertEqual(name, "polarig-0.1.0-py3-none-any.whl")
            with zipfile.ZipFile(os.path.join(out, name)) as z:
                names = set(z.namelist())
                self.assertLessEqual({"polarig/__init__.py", "polarig/client.py", "polarig/websocket.py",
                                      "polarig/errors.py", "polarig-0.1.0.dist-info/METADATA",
                                      "polarig-0.1.0.dist-info/RECORD", "polarig-0.1.0.dist-info/WHEEL"}, names)
                self.assertIn("Name: polarig", z.read("polarig-0.1.0.dist-info/METADATA").decode())
                record = z.read("polarig-0.1.0.dist-info/RECORD").decode()
                self.assertIn("polarig/client.py,sha256=", record)

    def test_sdist(self):
        with tempfile.TemporaryDirectory() as out:
            name = polarig_build.build_sdist(out)
            self.assertEqual(name, "polarig-0.1.0.tar.gz")

    @unittest.skipUnless(have_pip(), "pip is not installed for this python")
    def test_pip_install_without_an_index(self):
        with tempfile.TemporaryDirectory() as target:
            r = subprocess.run([sys.executable, "-m", "pip", "install", "--no-index", "--no-deps", "--quiet",
                                "--target", target, PYTHON_DIR], capture_output=True, text=True, timeout=120)
            self.assertEqual(r.returncode, 0, r.stdout + r.stderr)
            r = subprocess.run([sys.executable, "-c", "import polarig, sys; print(polarig.__version__, polarig.__file__)"],
                               capture_output=True, text=True, cwd=target, env={"PYTHONPATH": target}, timeout=60)
            self.assertEqual(r.returncode, 0, r.stderr)
            version, path = r.stdout.split()
            self.assertEqual(version, "0.1.0")
            self.assertTrue(path.startswith(target), path)


if __name__ == "__main__":
    unittest.main(verbosity=2)
