# Sourced by the scripts: MPI settings for running as root in containers.
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1
export OMPI_MCA_btl_tcp_if_include=lo HWLOC_COMPONENTS=-linux
export PYTHONDONTWRITEBYTECODE=1
