# open3d 0.20 ships generated stubs that reject valid calls (Tensor from numpy arrays, SizeVector
# lists): mypy reads this stub instead, which makes every open3d name Any.
from typing import Any

def __getattr__(name: str) -> Any: ...
