# Follow-up on the warm machine (within 30 s of the previous call): both arms of gpu_call1.sh on, same flags
# (no --keep-best: the flat and the terrain arm answer different questions). usage: bash gpu_call2.sh MINUTES
bash gpu_call1.sh "${1:-9.0}"
