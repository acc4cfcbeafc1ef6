# Follow-up on the warm machine (within 30 s of the previous call): both arms of gpu_call1.sh, on.
# usage: bash gpu_call2.sh MINUTES
bash gpu_call1.sh "${1:-9.0}"
