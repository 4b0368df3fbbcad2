"""Rewrite the build machine's Python include paths baked into the ROS 2 Jazzy wheels' CMake exports.

The PyPI wheels were built in a manylinux image, so about twenty exported
``*__rosidl_generator_pyExport.cmake`` files point at ``/opt/python/cp311-cp311/...``. CMake then
refuses to configure any interface package that depends on them. We point them at this interpreter's
include directory and numpy's. Idempotent: a file already fixed is left alone.

Usage: python fix_ros_wheel_cmake.py <venv prefix>
"""

import pathlib
import re
import sys
import sysconfig

import numpy

BAKED = re.compile(r"/opt/python/cp3\d+-cp3\d+/(include/python3\.\d+|lib/python3\.\d+/site-packages/numpy/_core/include)")


def local_path(match: re.Match) -> str:
    if match.group(1).startswith("include"):
        return sysconfig.get_paths()["include"]
    return numpy.get_include()


def main(prefix: str) -> int:
    fixed = 0
    for path in pathlib.Path(prefix, "share").glob("*/cmake/*.cmake"):
        text = path.read_text()
        new = BAKED.sub(local_path, text)
        if new != text:
            path.write_text(new)
            fixed += 1
    print(f"fix_ros_wheel_cmake: rewrote {fixed} CMake export file(s) under {prefix}/share")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else sys.prefix))
