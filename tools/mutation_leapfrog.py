"""Mutation check: leapfrog made first order (corrector dropped), in this process only."""
import sys
sys.path.insert(0, "tests")
import pytest
from psph.driver import Simulation
from psph.particles import FLUID

def first_order_leapfrog(self, dt):
    ps = self.ps
    n = ps.n_owned
    fl = ps.kind[:n] == FLUID
    x, v, e, a, de = ps.x[:n], ps.v[:n], ps.e[:n], ps.dv[:n], ps.de[:n]
    x += dt * v
    x[fl] += 0.5 * dt * dt * a[fl]
    v[fl] += dt * a[fl]
    e[fl] += dt * de[fl]
    self.evaluate(migrate=True)   # no corrector: v, e keep the Euler kick

Simulation._leapfrog = first_order_leapfrog
sys.exit(pytest.main(["-q", "-x", "tests/test_convergence.py", "-k", "time_order and leapfrog", "-p", "no:cacheprovider"]))
