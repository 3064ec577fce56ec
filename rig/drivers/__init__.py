"""Hardware drivers: thin pyserial/OpenCV/depthai shells around pure protocol code (DESIGN.md, layer 0)."""
