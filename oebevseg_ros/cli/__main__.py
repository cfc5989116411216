import sys

from oebevseg_ros.cli import main

sys.exit(main())
