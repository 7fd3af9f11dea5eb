#!/bin/bash
# diag.sh TAG overrides... : one run (ogdiag.py) with the R-WFS optical gains, the gate checks and
# the re-acquisitions logged, into TAG.json; one summary line appended to done.txt. Run from the
# top of the checkout; single-threaded BLAS so that two runs share two cores.
tag=$1; shift
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
s=$(date +%s)
PYTHONPATH=. python3 "$here/ogdiag.py" "$tag.json" "$@" > "$tag.out" 2> "$tag.log"
echo "$tag rc=$? wall=$(( $(date +%s) - s ))s $(cat "$tag.out")" >> done.txt
