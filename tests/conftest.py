"""Settings for the whole suite, made before any test module is imported.

gRPC's fork handlers off (``GRPC_ENABLE_FORK_SUPPORT=false``). The MAVSDK tests load
grpcio (1.86) into the pytest process, and every child a test starts is forked there
(``gcs_scripts.spawn`` passes a ``preexec_fn``, so ``subprocess`` must fork). With fork
support on, gRPC's handler restarts its poller thread in the child; ``close_fds`` then
closes the poller's epoll descriptor before ``exec``, and the child aborts
("Epoll1Poller encountered epoll_wait error: Bad file descriptor": grpc/grpc issue
#43055, open). It killed MAVProxy once in a full suite (tests/test_signing.py); a
repro here (an idle channel, then ``Popen`` with a ``preexec_fn``) lost 4 of 2300
children with the default and none of 2300 with the handlers off. No test forks a
process that uses gRPC, so nothing needs them.
"""
import os

os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")
