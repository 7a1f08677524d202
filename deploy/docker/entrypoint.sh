#!/bin/sh
# Entrypoint of the mcalflow image.
#   IMAGE run ... | sim ... | summarize ... | demo | --help   mcalflow with these arguments
#   IMAGE dask scheduler ... | python ... | sh                 that program, when on the PATH
#   IMAGE dask-scheduler ... | dask-worker ...                dask scheduler / dask worker:
#       the names the `dask` Helm chart's templates still call, which distributed no
#       longer installs
# Kubernetes manifests that set `command:` bypass this script.
set -e
case "${1:-}" in
    dask-scheduler) shift; exec dask scheduler "$@" ;;
    dask-worker) shift; exec dask worker "$@" ;;
esac
if [ "$#" -gt 0 ] && command -v "$1" >/dev/null 2>&1; then
    exec "$@"
fi
exec mcalflow "$@"
