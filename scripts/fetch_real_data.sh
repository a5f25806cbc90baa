#!/usr/bin/env bash
# Fetch the two small real posed RGB-D sequences the project trains and validates on:
#   DEST/redkitchen/    1,000 frames of 7-Scenes RedKitchen (github.com/andyzeng/tsdf-fusion-python, data/)
#   DEST/tsdf_sample/   50 close-range frames (github.com/andyzeng/tsdf-fusion, old-version/data/sample/)
# each as frame-NNNNNN.{color.jpg|png,depth.png,pose.txt} + camera-intrinsics.txt (riav_core.data.rgbd_folder).
#
#   scripts/fetch_real_data.sh [DEST]        # default DEST: data/real in the repository
#
# Sources can be overridden (a URL or a local git repository), e.g. for an offline mirror:
#   RIAV_TSDF_FUSION_PYTHON_URL=/path/to/tsdf-fusion-python RIAV_TSDF_FUSION_URL=/path/to/tsdf-fusion \
#   scripts/fetch_real_data.sh
#
# Idempotent: a folder this script completed (it holds .fetched) is left as it is. It never deletes or
# overwrites what it did not write: a DEST/redkitchen or DEST/tsdf_sample it did not write is left alone
# (the script says so and exits 1), and each folder appears only when complete (staged, then renamed).
set -euo pipefail

repo_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
dest="${1:-$repo_root/data/real}"
python_url="${RIAV_TSDF_FUSION_PYTHON_URL:-https://github.com/andyzeng/tsdf-fusion-python}"
fusion_url="${RIAV_TSDF_FUSION_URL:-https://github.com/andyzeng/tsdf-fusion}"
marker=".fetched"

mkdir -p "$dest"
work="$(mktemp -d "$dest/.fetch.XXXXXX")"
trap 'rm -rf "$work"' EXIT   # only the scratch folder made above

# A local repository path becomes a file:// URL, so that --depth 1 applies to it too.
as_url() {
    if [[ -d "$1" ]]; then echo "file://$(cd "$1" && pwd)"; else echo "$1"; fi
}

# A local repository serves partial clones too (GitHub does by default), so that a mirror lacking the
# repositories' large files (images/*.gif) still gives the folder asked for.
local_upload_pack="git -c uploadpack.allowFilter=true -c uploadpack.allowAnySHA1InWant=true upload-pack"

# clone URL SUBDIR TARGET: a shallow clone that checks out only SUBDIR (sparse where the server allows).
clone() {
    local url subdir target
    url="$(as_url "$1")"; subdir="$2"; target="$3"
    local pack=(); [[ "$url" == file://* ]] && pack=(--upload-pack "$local_upload_pack")
    git clone --quiet --depth 1 --no-checkout --filter=blob:none "${pack[@]}" "$url" "$target" 2>/dev/null \
        || { rm -rf "$target"; git clone --quiet --depth 1 --no-checkout "$url" "$target"; }
    [[ "$url" == file://* ]] && git -C "$target" config remote.origin.uploadpack "$local_upload_pack"
    git -C "$target" sparse-checkout set --no-cone "/$subdir/" >/dev/null 2>&1 || true
    git -C "$target" checkout --quiet
    [[ -d "$target/$subdir" ]] || { echo "fetch_real_data: $url has no $subdir/" >&2; return 1; }
}

# place NAME SOURCE_DIR INTRINSICS_FILE EXPECTED_FRAMES: stage the frames + intrinsics, then rename into DEST/NAME.
place() {
    local name="$1" source="$2" intrinsics="$3" expected="$4" stage frames
    stage="$work/$name"
    mkdir -p "$stage"
    cp "$source"/frame-* "$stage"/
    cp "$intrinsics" "$stage/camera-intrinsics.txt"
    frames="$(find "$stage" -maxdepth 1 -name 'frame-*.pose.txt' | wc -l)"
    if [[ "$frames" -ne "$expected" ]]; then
        echo "fetch_real_data: $name has $frames frames, expected $expected; not placed" >&2
        return 1
    fi
    echo "$frames frames from $5" > "$stage/$marker"
    if [[ -e "$dest/$name" ]]; then  # appeared meanwhile: never replaced
        echo "fetch_real_data: $dest/$name appeared while fetching; left alone" >&2
        return 1
    fi
    mv "$stage" "$dest/$name"
    echo "fetch_real_data: $dest/$name: $frames frames"
}

# needed NAME: 0 when DEST/NAME is still to be fetched; 1 when done before or when it is someone else's.
needed() {
    if [[ -f "$dest/$1/$marker" ]]; then
        echo "fetch_real_data: $dest/$1 is already there"
        return 1
    fi
    if [[ -e "$dest/$1" ]]; then
        echo "fetch_real_data: $dest/$1 exists and was not written by this script; left alone" >&2
        status=1
        return 1
    fi
    return 0
}

status=0
if needed redkitchen; then
    clone "$python_url" data "$work/tsdf-fusion-python"
    place redkitchen "$work/tsdf-fusion-python/data" "$work/tsdf-fusion-python/data/camera-intrinsics.txt" 1000 \
        "$python_url data/" || status=1
fi
if needed tsdf_sample; then
    clone "$fusion_url" old-version/data/sample "$work/tsdf-fusion"
    place tsdf_sample "$work/tsdf-fusion/old-version/data/sample" \
        "$work/tsdf-fusion/old-version/data/sample/intrinsics.K.txt" 50 "$fusion_url old-version/data/sample/" \
        || status=1
fi
exit "$status"
