"""The bottom layer: what every package may import (errors, small interfaces), importing nothing of ours."""
