#!/usr/bin/env bash
# torch's CPU-only build, from PyTorch's own index, before the rest of the install (Makefile). On Linux,
# PyPI's torch wheel is the CUDA build (gigabytes of GPU libraries this project never loads). Installs the
# version pyproject.toml pins; offline, or where the index cannot be reached, pip's own configured indexes
# provide torch instead (a mirror with the +cpu wheel, as on the project's CI machine).
set -euo pipefail
pip="$1"
index="https://download.pytorch.org/whl/cpu"
pin=$(grep -o '"torch==[^"]*"' pyproject.toml | tr -d '"' || true)
[ -n "$pin" ] || { echo "install-cpu-torch: no torch pin in pyproject.toml" >&2; exit 1; }
python=$(dirname "$pip")/python
[ -x "$python" ] || { echo "install-cpu-torch: no python beside $pip (give the venv's pip)" >&2; exit 1; }
if "$python" -c "import importlib.metadata as m, sys; v = m.version('torch'); sys.exit(0 if v.startswith('${pin#torch==}') and '+cpu' in v else 1)" 2>/dev/null; then
  exit 0   # already there
fi
if "$python" -c "import urllib.request; urllib.request.urlopen('$index/torch/', timeout=5)" 2>/dev/null; then
  echo "installing $pin (CPU build) from $index"
  "$pip" install -q --index-url "$index" "$pin" || echo "note: $pin is not installable from $index; torch comes from pip's configured indexes"
else
  echo "note: $index cannot be reached; torch comes from pip's configured indexes"
fi
