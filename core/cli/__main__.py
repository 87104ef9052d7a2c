"""`python -m neuvol.core.cli` (and `torchrun -m neuvol.core.cli`, and the Blender add-on's training
process) runs the command line."""
import sys

from .commands import main

sys.exit(main())
