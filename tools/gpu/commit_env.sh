# Sourced by tools/gpu/gpu_queue.sh and tools/gpu/gpu_study.sh: `commit_env` exports this
# tree's commit and dirty flag (DCSL_COMMIT, DCSL_DIRTY) for a copy of it without .git, which
# dcsl_jax/provenance.py reads; outside a git checkout it does nothing.
commit_env() {
  if [ -e .git ] && DCSL_COMMIT=$(git rev-parse HEAD 2>/dev/null); then
    DCSL_DIRTY=0
    [ -n "$(git status --porcelain 2>/dev/null)" ] && DCSL_DIRTY=1
    export DCSL_COMMIT DCSL_DIRTY
  fi
}
