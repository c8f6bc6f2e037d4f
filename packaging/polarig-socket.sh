# The system polarigd's socket for the polarig command: an operator's shell has
# XDG_RUNTIME_DIR set, which would otherwise point the command at a per-user
# daemon (PROTOCOL.md's resolution order). Installed as /etc/profile.d/polarig.sh.
if [ -z "${POLARIG_SOCKET:-}" ] && [ -S /run/polarig/polarigd.sock ]; then
  export POLARIG_SOCKET=/run/polarig/polarigd.sock
fi
