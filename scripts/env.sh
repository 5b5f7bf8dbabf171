# Sourced by the scripts: MPI settings for running as root in containers.
export OMPI_ALLOW_RUN_AS_ROOT=1 OMPI_ALLOW_RUN_AS_ROOT_CONFIRM=1
export OMPI_MCA_rmaps_base_oversubscribe=1
export OMPI_MCA_btl_tcp_if_include=lo HWLOC_COMPONENTS=-linux
export PYTHONDONTWRITEBYTECODE=1
# mpirun answers SIGINT/SIGTERM with SIGCONT to the ranks, SIGTERM after this many seconds
# and SIGKILL as many later (default 1): 5 s to finish the step and close the files.
export OMPI_MCA_odls_base_sigkill_timeout=5
