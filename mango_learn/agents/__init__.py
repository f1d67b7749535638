"""The algorithms, one per file; ``AGENTS`` maps each CLI name to its class."""

from mango_learn.agents.gcivl_ctde import GCIVLCTDE
from mango_learn.agents.gcmbc import GCMBC
from mango_learn.agents.gcomar import GCOMAR
from mango_learn.agents.gcomiga import GCOMIGA
from mango_learn.agents.hiql_ctde import HIQLCTDE
from mango_learn.agents.icrl import ICRL
from mango_learn.agents.igcivl import IGCIVL
from mango_learn.agents.ihiql import IHIQL

AGENTS = {
    "gcmbc": GCMBC,
    "icrl": ICRL,
    "ihiql": IHIQL,
    "hiql-ctde": HIQLCTDE,
    "gcomiga": GCOMIGA,
    "gcomar": GCOMAR,
    "igcivl": IGCIVL,
    "gcivl-ctde": GCIVLCTDE,
}
