"""``python -m sgrl.kernels build [--optional]``: builds sgrl's native kernels
(``sgrl.kernels.native.build``; the Makefile runs it after installing)."""

import sys

from sgrl.kernels import native

if __name__ == "__main__":
    sys.exit(native.main())
