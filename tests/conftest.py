import sys
from pathlib import Path

# test modules import shared helpers from one another by name (e.g. from test_service_support import ...)
sys.path.insert(0, str(Path(__file__).parent))
