"""``python -m sgrl.kernels``: one line, whether sgrl's native kernels run here
(``sgrl.kernels.native.status``; the Makefile prints it after installing)."""

from sgrl.kernels import native

if __name__ == "__main__":
    print(native.status())
