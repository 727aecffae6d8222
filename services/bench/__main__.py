"""``python -m services.bench probe-master CONFIG ENDPOINT OUT``: the master process the
master figure and the load rig start (not for direct use; run ``nsres bench``)."""

import logging
import sys

from services.bench.master import probe_master

if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "probe-master":
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
        sys.exit(probe_master(*sys.argv[2:]))
    sys.exit("usage: python -m services.bench probe-master CONFIG ENDPOINT OUT (use nsres bench)")
