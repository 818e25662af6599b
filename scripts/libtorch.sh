#!/usr/bin/env bash
# LibTorch for the trainer's `tch` feature (burn's LibTorch backend), from PyPI alone: the
# `torch` wheel's C++ libraries and headers, and the two small CUDA runtime libraries that
# its CPU library is linked against (they load without a GPU). The wheel is PyPI's CUDA build
# (the CPU-only wheels live outside the registries); this keeps its CPU part: the CUDA
# library is left out, and the one-page `libtorch.so` shim in front of it is replaced by an
# empty library of that name, since tch links it but needs nothing from it.
#
# Prints the folder to give cargo as LIBTORCH; the build also needs LD_LIBRARY_PATH=$LIBTORCH/lib
# at run time. About 0.9 GB downloaded once, 0.5 GB kept.
set -euo pipefail

TORCH_VERSION="2.9.0"   # what tch 0.22 (burn-tch 0.22.1) is built against
CUDA_RUNTIME="12.8.90"  # the versions torch 2.9.0 requires
ROOT="${LIBTORCH_HOME:-$HOME/.cache/gen2act}"
DEST="$ROOT/libtorch-$TORCH_VERSION-cpu"

if [[ -f "$DEST/build-version" && -f "$DEST/lib/libtorch_cpu.so" ]]; then
    echo "$DEST"
    exit 0
fi

work="$(mktemp -d "$ROOT/libtorch-download.XXXXXX")"
trap 'rm -rf "$work"' EXIT
echo "downloading torch $TORCH_VERSION from PyPI into $work" >&2
python3 -m pip download --quiet --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 -d "$work" "torch==$TORCH_VERSION" >&2
python3 -m pip download --quiet --no-deps --only-binary=:all: -d "$work" \
    "nvidia-cuda-runtime-cu12==$CUDA_RUNTIME" "nvidia-cuda-cupti-cu12==$CUDA_RUNTIME" >&2

stage="$work/stage"
mkdir -p "$stage/lib"
python3 - "$work" "$stage" <<'EOF'
import pathlib, shutil, sys, zipfile
work, stage = map(pathlib.Path, sys.argv[1:])
keep_lib = {"libtorch_cpu.so", "libc10.so", "libgomp.so.1", "libcudart.so.12", "libcupti.so.12"}
for wheel in work.glob("*.whl"):
    with zipfile.ZipFile(wheel) as z:
        for info in z.infolist():
            name = info.filename
            base = name.rsplit("/", 1)[-1]
            if name.startswith("torch/include/") and not name.endswith("/"):
                target = stage / "include" / name[len("torch/include/"):]
            elif name.endswith(tuple(keep_lib)) and "/lib/" in name:
                target = stage / "lib" / base
            else:
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with z.open(info) as src, open(target, "wb") as dst:
                shutil.copyfileobj(src, dst)
            target.chmod(0o755 if base.endswith((".so", ".so.1", ".so.12")) else 0o644)
EOF
for lib in libtorch_cpu.so libc10.so libgomp.so.1 libcudart.so.12 libcupti.so.12; do
    [[ -f "$stage/lib/$lib" ]] || { echo "error: $lib is not in the downloaded wheels" >&2; exit 1; }
done
ln -sf libgomp.so.1 "$stage/lib/libgomp.so"
echo "" | gcc -shared -x c - -o "$stage/lib/libtorch.so" -Wl,-soname,libtorch.so
echo "$TORCH_VERSION" > "$stage/build-version"
rm -rf "$DEST"
mv "$stage" "$DEST"
echo "$DEST"
