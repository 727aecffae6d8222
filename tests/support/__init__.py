"""What the tests share, once each: waits, process groups, message factories, run folders.

- :mod:`tests.support.tiers`: the ``process``/``root`` marks a fixture gives its tests, and
  the guard that fails a test outside the ``process`` tier which starts a process;
- :mod:`tests.support.fixtures`: the shared fixtures (a linked pair of bus sessions, a run
  id, clusters and the in-process reference runs), loaded by ``tests/conftest.py``;
- :mod:`tests.support.waiting`: ``wait_for``, waiting on events with a bounded timeout;
- :mod:`tests.support.processes`: :class:`~tests.support.processes.ProcessGroup`, the
  processes one test started, each logging to a file;
- :mod:`tests.support.cluster`: a router and nsres services as processes, and the check
  that a run equals the in-process run of its config;
- :mod:`tests.support.budgets`: the tiny configs and command lines of the process tests;
- :mod:`tests.support.messages`: valid wire messages, with the fields a test cares about;
- :mod:`tests.support.bus`: zenoh configs and sessions built as the commands build them;
- :mod:`tests.support.runs`: run folders, hand-made or written by an in-process run;
- :mod:`tests.support.archives`: archive.bin files and RAM BCs, and damage to them;
- :mod:`tests.support.security`: make-certs.sh and clients of the secured bus;
- :mod:`tests.support.netns`: network namespaces standing in for lab machines;
- :mod:`tests.support.liar`: a worker that lies about its returns (run as a module).

It is a package (``tests.support``) on purpose; ``tests/common/`` has no ``__init__.py`` on
purpose too: with one, pytest would import it as the package ``common`` and shadow the
library under test.
"""
