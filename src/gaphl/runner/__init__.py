"""The cached stage runner: ``python -m gaphl.pipeline run|status|clean`` (DVC-like semantics).

``pipeline.yaml`` (next to this repo's ``src/``) declares

- ``params:``   groups of stage settings, ``{group: {leaf_field_name: value}}``;
- ``stages:``   per stage ``cmd``, ``deps`` (files/dirs, and upstream outputs written ``<stage>/<out>``),
                ``params`` (group names or dotted ``group.leaf`` keys) and ``outs`` (output names);
- ``profiles:`` ``{profile: {"group.leaf": value}}`` overrides (``smoke``, ``cpu``, ``gpu``, ``paper``).

A stage is called as ``<cmd> --out-dir <tmp> --<leaf> <value>... --<upstream-out>-dir <path>...`` with
``python`` in ``cmd`` replaced by the running interpreter (``sys.executable``), cwd = the repo root.

Publishing: a param named ``publish_dir`` is never passed to the stage and is not part of its key. With
``run --publish`` the runner copies the files a stage listed in ``<artifact>/publish.json`` into that dir
(relative to the root) once the stage is up to date, cached or not; without ``--publish`` nothing outside
the artifacts folder is written (``make test`` and ``make reproduce`` leave the git tree clean).

Unhashed: only the declared ``outs`` are hashed. Everything else a stage writes beside them (``run_info/``
with wall times, throughput, device and TensorBoard logs; ``config.json``, ``metrics.json``,
``publish.json``) is kept in the artifact and listed in the manifest under ``unhashed``, so a rebuild on
the same inputs reproduces the output hashes and downstream stays cached.

Cache key: sha256 of the JSON of the *key parts*: ``cmd``, ``script`` (hash of the stage's script),
``deps`` (hash of every other file/dir dep), ``imports`` (``{path: sha256}`` of the files of a package dep,
e.g. ``src/gaphl``, that the script imports transitively: ``import_closure``), ``params`` (resolved
values), ``upstream`` (sha256 of each upstream output, from its verified manifest) and ``versions``
(python, jax, jaxlib, mujoco, mujoco-mjx, brax, flax). Device, host, wall time and git SHA are recorded in
the manifest but are not part of the key (the same code on CPU and GPU shares a key within a profile).

Layout: ``artifacts/<profile>/<stage>/<key>/{<outs>..., manifest.json, params.json, stage.log}`` and
``artifacts/<profile>/<stage>/latest`` -> ``<key>`` (a relative symlink, replaced atomically) pointing
at the last good artifact. A stage runs into ``.tmp-<key>-<pid>/`` and is renamed to ``<key>/`` only
when it exits 0 and wrote every declared output; otherwise (a crash, Ctrl-C, a missing output) the temp
dir is removed and ``latest`` keeps pointing at the previous good artifact. The stage runs in its own
process group; the runner stops that group when it is interrupted (SIGINT, SIGTERM, SIGHUP) or fails, and
on Linux the kernel kills the stage if the runner itself is killed.

Locking: ``run`` and ``clean`` hold ``artifacts/<profile>/.lock`` (``fcntl.flock``; the file names the
holder's pid, command and start time). A second ``run`` or a ``clean`` of a locked profile exits with
code 3 and one line naming the holder; ``status`` prints a ``locked by`` line. ``run`` and ``status`` remove
(one line each) the temp dirs whose runner pid is no longer alive.

Output verification: the manifest records, per output file, its size, mtime and sha256.
``run`` re-hashes every file of an artifact fully (streaming sha256: 0.21 s for a 100 MB file on the CI
CPU) before trusting it as a cache hit or as an upstream input; ``status`` is cheaper: it re-hashes only
files whose size or mtime changed since the manifest was written (a same-size, same-mtime in-place edit
is caught by ``run``). A failed run's log is kept as ``artifacts/<profile>/<stage>/failed.log``.

Modules: ``config`` (pipeline.yaml), ``hashing`` (file hashes, import closures), ``cache`` (keys, manifests,
status), ``execute`` (one stage run), ``lock`` (run lock, stale temp dirs), ``commands`` (run / status /
clean, the command line). ``gaphl.pipeline`` re-exports them and stays the entry point.
"""
