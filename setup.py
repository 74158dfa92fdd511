"""The one compiled part of hodata: region decoding of JPEGs (hodata/_jpegregion.c), linked against
the system's libjpeg-turbo. It is optional: without a C compiler or the libjpeg headers
(Debian/Ubuntu: libjpeg-dev; Fedora: libjpeg-turbo-devel; macOS: brew install jpeg-turbo) the
build skips it and hodata decodes whole images instead (hodata.jpegregion.available is False).
Everything else is in pyproject.toml."""

import os

from setuptools import Extension, setup

include_dirs, library_dirs = [], []
for prefix in filter(None, [os.environ.get("JPEG_PREFIX"), "/opt/homebrew/opt/jpeg-turbo", "/usr/local/opt/jpeg-turbo"]):
    if os.path.isdir(os.path.join(prefix, "include")):
        include_dirs.append(os.path.join(prefix, "include"))
        library_dirs.append(os.path.join(prefix, "lib"))

setup(ext_modules=[Extension("hodata._jpegregion", sources=["hodata/_jpegregion.c"], libraries=["jpeg"],
                             include_dirs=include_dirs, library_dirs=library_dirs, optional=True)])
