"""Read a 3DGS PLY with plyfile (PyPI), the reader many splat tools build on, and print what a
splat viewer sees: the vertex count, the property names in order, and the first splat's values.
Usage: python3 read_splat_ply.py FILE"""
import json
import sys

from plyfile import PlyData

ply = PlyData.read(sys.argv[1])
vertex = ply["vertex"]
names = [p.name for p in vertex.properties]
first = {n: float(vertex[n][0]) for n in names}
print(json.dumps({"count": vertex.count, "properties": names, "types": [p.val_dtype for p in vertex.properties], "first": first}))
