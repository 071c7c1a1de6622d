"""The compiled part of lapsight built at install time: the cropped JPEG decoder over
libjpeg-turbo (src/lapsight/sources/_jpeg_build.py). The tracker's kernels are built ahead of
time by the Makefile after the install (src/lapsight/_kernels_build.py: it needs the installed
numba). Everything else is in pyproject.toml."""

from setuptools import setup

setup(cffi_modules=["src/lapsight/sources/_jpeg_build.py:ffibuilder"])
