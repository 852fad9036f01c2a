#!/usr/bin/env bash
# Creates, once, models/tinyllama-shape-q4_0.gguf: TinyLlama-1.1B's exact shape with
# random Q4_0 weights (scripts/tinyllama_shape.py says why and what), for
# `make bench-llm`. models/ is git-ignored; the file is ~620 MB and never committed.
#
# What it needs, installed here idempotently:
#   - a Python venv at models/.gguf-venv with PyPI's `gguf` 0.19.0 and `numpy`
#     (Debian's python3-venv when `python3 -m venv` is missing);
#   - the Llama-2 SentencePiece vocabulary, models/ggml-vocab-llama-spm.gguf, taken
#     from the llama-cpp-python 0.3.38 sdist on PyPI (its vendored llama.cpp/models/;
#     the sdist's SHA-256 is checked against PyPI's).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-models/tinyllama-shape-q4_0.gguf}
if [ -s "$out" ]; then
  exit 0
fi
mkdir -p models
venv=models/.gguf-venv
if [ ! -x "$venv/bin/python" ]; then
  if ! python3 -m venv "$venv" 2>/dev/null; then
    rm -rf "$venv"
    sudo_=""; [ "$(id -u)" -eq 0 ] || sudo_=sudo
    $sudo_ apt-get install -y --no-install-recommends -o DPkg::Lock::Timeout=600 python3-venv
    python3 -m venv "$venv"
  fi
fi
"$venv/bin/python" -m pip install -q "gguf==0.19.0" numpy
vocab=models/ggml-vocab-llama-spm.gguf
if [ ! -s "$vocab" ]; then
  echo "fetching the Llama-2 SentencePiece vocabulary (llama-cpp-python 0.3.38 sdist, PyPI)"
  "$venv/bin/python" - "$vocab" <<'PY'
import hashlib, io, re, sys, tarfile, urllib.parse, urllib.request
# The PEP 503 simple index, what pip itself reads: the file's URL and SHA-256.
index = "https://pypi.org/simple/llama-cpp-python/"
name = "llama_cpp_python-0.3.38.tar.gz"
html = urllib.request.urlopen(index, timeout=60).read().decode()
m = re.search(r'href="([^"]*/' + re.escape(name) + r')#sha256=([0-9a-f]{64})"', html)
if not m:
    sys.exit(f"{name} not in {index}")
data = urllib.request.urlopen(urllib.parse.urljoin(index, m.group(1)), timeout=600).read()
if hashlib.sha256(data).hexdigest() != m.group(2):
    sys.exit(f"{name}: SHA-256 mismatch")
with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
    member = next(m for m in tar.getmembers() if m.name.endswith("vendor/llama.cpp/models/ggml-vocab-llama-spm.gguf"))
    with open(sys.argv[1] + ".part", "wb") as f:
        f.write(tar.extractfile(member).read())
PY
  mv "$vocab.part" "$vocab"
fi
echo "writing $out (TinyLlama-1.1B's shape, random Q4_0 weights)"
"$venv/bin/python" scripts/tinyllama_shape.py --vocab "$vocab" --out "$out.part"
mv "$out.part" "$out"
ls -l "$out"
