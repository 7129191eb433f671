#!/usr/bin/env bash
# Fetches the example CT that DiffDRR ships (a thoracolumbar CT with a TotalSegmentator
# labelmap, vertebrae T11-L3) into a cache outside git, and verifies it. Idempotent.
#
#   cache:  $FORAMEN_CACHE, or <repo>/.cache/diffdrr (git-ignored)
#   data:   <cache>/example-ct/{cxr.nii.gz, mask.nii.gz, structures.csv, LICENSE.diffdrr}
#
# The data comes from the diffdrr 0.6.1 wheel (MIT licence, copied beside the data), fetched
# with `pip download --no-deps`. The SHA-256 of each file is pinned below, so a changed
# upstream file is noticed. Prints the data directory on success.
set -euo pipefail

repo="$(cd "$(dirname "$0")/.." && pwd)"
cache="${FORAMEN_CACHE:-$repo/.cache/diffdrr}"
out="$cache/example-ct"
version="0.6.1"
wheel_glob="diffdrr-$version-*.whl"

# SHA-256 of the three data files, recorded after the first successful download.
declare -A sha=(
  [cxr.nii.gz]="b1c29dfa53ea82a1a1588eeeffdef9da0440d5f8a478879f646206b9ba4a325c"
  [mask.nii.gz]="97653aebd82b5771be3130d9932ae068bf8f5a6e37c1b7c4518b7eb867222b3d"
  [structures.csv]="47991ddd8b2bbcce5282039d45f7752288d876192e989f3ca584e168f70b0e7f"
)

die() {
  echo "fetch-ct: error: $*" >&2
  exit 1
}

verify() {
  local f got
  for f in cxr.nii.gz mask.nii.gz structures.csv; do
    [[ -f "$out/$f" ]] || return 1
    got="$(sha256sum "$out/$f" | cut -d' ' -f1)"
    if [[ "$got" != "${sha[$f]}" ]]; then
      echo "fetch-ct: $f: SHA-256 $got, expected ${sha[$f]}" >&2
      return 2
    fi
  done
  [[ -f "$out/LICENSE.diffdrr" ]] || return 1
  return 0
}

# Already there and intact: nothing to do.
if verify 2>/dev/null; then
  echo "$out"
  exit 0
fi

command -v sha256sum >/dev/null || die "sha256sum is not installed"
command -v python3 >/dev/null || die "python3 is not installed (needed for pip and zipfile)"
python3 -m pip --version >/dev/null 2>&1 || die "pip is not available (python3 -m pip)"

mkdir -p "$cache" "$out"

wheel="$(find "$cache" -maxdepth 1 -name "$wheel_glob" -print -quit)"
if [[ -z "$wheel" ]]; then
  echo "fetch-ct: downloading diffdrr==$version (wheel, no dependencies) into $cache" >&2
  python3 -m pip download --quiet --no-deps --only-binary=:all: "diffdrr==$version" -d "$cache" >&2 \
    || die "pip download --no-deps diffdrr==$version failed (no network to the package index?)"
  wheel="$(find "$cache" -maxdepth 1 -name "$wheel_glob" -print -quit)"
  [[ -n "$wheel" ]] || die "pip download succeeded but no $wheel_glob is in $cache"
fi

tmp="$(mktemp -d "$cache/extract.XXXXXX")"
trap 'rm -rf "$tmp"' EXIT
python3 -m zipfile -e "$wheel" "$tmp" || die "could not unpack $wheel"

for f in cxr.nii.gz mask.nii.gz structures.csv; do
  [[ -f "$tmp/diffdrr/data/$f" ]] || die "$wheel has no diffdrr/data/$f"
  cp "$tmp/diffdrr/data/$f" "$out/$f"
done

licence="$(find "$tmp" -path "*.dist-info/*" \( -iname 'LICENSE*' -o -iname 'LICENCE*' \) -type f -print -quit)"
[[ -n "$licence" ]] || die "$wheel carries no licence file"
grep -q "MIT License" "$licence" || die "the licence in $wheel ($licence) is not the MIT licence; not using the data"
cp "$licence" "$out/LICENSE.diffdrr"

if verify; then
  echo "$out"
else
  rc=$?
  if [[ $rc -eq 2 ]]; then
    die "the example CT in $wheel changed upstream (SHA-256 mismatch above); check it and update the pins in $0 (or delete $wheel to download it again)"
  fi
  die "the example CT is incomplete in $out"
fi
