"""Plants (thesis (2.1)–(2.7), (2.13), (3.4), (3.6)): one module per model, every thesis parameter
set as a named constant."""

from .base import Plant as Plant
from .duffing import DUFFING_APPROX as DUFFING_APPROX
from .duffing import DUFFING_EXACT as DUFFING_EXACT
from .duffing import DUFFING_GENERATOR as DUFFING_GENERATOR
from .duffing import Duffing as Duffing
from .lti import LTI_APPROX_OVER as LTI_APPROX_OVER
from .lti import LTI_APPROX_UNDER as LTI_APPROX_UNDER
from .lti import LTI_EXACT as LTI_EXACT
from .lti import FirstOrderLTI as FirstOrderLTI
from .vanderpol import VDP_APPROX as VDP_APPROX
from .vanderpol import VDP_EXACT as VDP_EXACT
from .vanderpol import VDP_GENERATOR as VDP_GENERATOR
from .vanderpol import VanDerPol as VanDerPol
from .t1dm import T1DM as T1DM
from .t1dm import T1DM_TABLE_2_1 as T1DM_TABLE_2_1
from .t1dm import Meals as Meals
