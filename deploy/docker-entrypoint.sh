#!/usr/bin/env bash
# The image's entrypoint: `gacqd`, unless the first argument is some other program.
#
#   docker run IMAGE run --preset pga-me-td3 ...   -> gacqd run --preset pga-me-td3 ...
#   docker run IMAGE                               -> gacqd --help
#   docker run IMAGE bash                          -> bash  (the Ray cluster launcher starts its
#                                                     containers as `docker run ... IMAGE bash`)
#   docker run IMAGE ray start ...                 -> ray start ...
set -e

case "${1:-}" in
  "" )
    exec gacqd --help ;;
  -* | tasks | evaluate | archive | run | resume | compare | replay )
    exec gacqd "$@" ;;
esac
if command -v "$1" >/dev/null 2>&1; then
  exec "$@"
fi
exec gacqd "$@"
