"""The algorithms, one per file; ``AGENTS`` maps each CLI name to its class."""

from mango_learn.agents.gcmbc import GCMBC
from mango_learn.agents.icrl import ICRL
from mango_learn.agents.igcivl import IGCIVL
from mango_learn.agents.ihiql import IHIQL

AGENTS = dict(gcmbc=GCMBC, icrl=ICRL, ihiql=IHIQL, igcivl=IGCIVL)
