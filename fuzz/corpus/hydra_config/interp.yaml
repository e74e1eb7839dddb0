a: ${b}
b: ${c.d}
c:
  d: 3
e: x${a}y
f: ${f}
