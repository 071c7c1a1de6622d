"""The one compiled part of lapsight: the cropped JPEG decoder over libjpeg-turbo
(src/lapsight/sources/_jpeg_build.py). Everything else is in pyproject.toml."""

from setuptools import setup

setup(cffi_modules=["src/lapsight/sources/_jpeg_build.py:ffibuilder"])
