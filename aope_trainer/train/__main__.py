"""train.sh: `python -m aope_trainer.train …` is aope_trainer.train.run's main(), with the stop signals set before
its imports (seconds of torch): a Ctrl-C at any moment is one line."""

import sys

from aope_trainer.train.stop import exit_code, install_stop_signals

install_stop_signals()
try:
    from aope_trainer.train.run import main
except KeyboardInterrupt as stop:
    print("train: interrupted; nothing written", file=sys.stderr)
    sys.exit(exit_code(stop))
sys.exit(main())
