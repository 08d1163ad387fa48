"""``python -m experiments._first_step ARGS``: ``python -m jaxface ARGS``, and when its job's first step ended.

The job's loop reports every step to its progress display (``jaxface.job.progress.Progress.update``, called right
after the step, with or without ``--quiet``); this runner wraps that method when the module is first imported (an
import hook: nothing is imported earlier than the command imports it) and writes the wall-clock time (``time.time()``)
of the first call to the file ``$JAXFACE_FIRST_STEP_FILE``. ``experiments/bench_startup.py`` subtracts the time it
started the process: the start as a user sees it, interpreter included.
"""

import importlib.abc
import importlib.machinery
import os
import runpy
import sys
import time

_TARGET = "jaxface.job.progress"


def _patch(module) -> None:
    original = module.Progress.update
    path = os.environ.get("JAXFACE_FIRST_STEP_FILE")
    done = []

    def update(self, *args, **kwargs):
        if not done and path:
            done.append(True)
            with open(path, "w", encoding="utf-8") as handle:
                handle.write(repr(time.time()))
        return original(self, *args, **kwargs)

    module.Progress.update = update


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != _TARGET:
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_and_patch(module):
            exec_module(module)
            _patch(module)

        spec.loader.exec_module = exec_and_patch
        return spec


if __name__ == "__main__":
    sys.meta_path.insert(0, _Finder())
    sys.argv = ["jaxface", *sys.argv[1:]]
    runpy.run_module("jaxface", run_name="__main__", alter_sys=True)
