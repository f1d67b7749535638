"""The algorithms, one per file. ``AGENTS`` maps each offline baseline's CLI name to its class (what ``fit``
trains); ``ONLINE_AGENTS`` holds the online learners, trained by their own loops (SAC: ``mango-learn expert
train``). tests/test_learn_contract.py holds both to the contract."""

from mango_learn.agents.gcivl_ctde import GCIVLCTDE
from mango_learn.agents.gcmbc import GCMBC
from mango_learn.agents.gcomar import GCOMAR
from mango_learn.agents.gcomiga import GCOMIGA
from mango_learn.agents.hiql_ctde import HIQLCTDE
from mango_learn.agents.icrl import ICRL
from mango_learn.agents.igcivl import IGCIVL
from mango_learn.agents.ihiql import IHIQL
from mango_learn.agents.sac import SAC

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

ONLINE_AGENTS = {"sac": SAC}  # online, single-agent: the directional ant expert's learner (mango_learn.expert)
