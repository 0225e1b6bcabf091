"""``python -m sb3_stream.zoo``: rl_zoo3 with the stream-x algorithms (see :mod:`sb3_stream.zoo`)."""

import sys

from sb3_stream.zoo import main

if __name__ == "__main__":
    sys.exit(main())
