"""Contact: the slide-line correction of eq. (3), rigid walls, the search of points that
penetrate boundary segments, the boundary of the active FE region across ranks, and the
slide lines between FE bodies (ALGORITHM.md §5.2)."""

from .segments import Contacts, contact_search_radius, find_contacts, segment_geometry
from .slide_line import ContactMassError, SlideLineResult, slide_line_apply, slide_line_correct
from .surface import BoundaryTracker, NodeExchange, boundary_segments

__all__ = ["BoundaryTracker", "ContactMassError", "Contacts", "NodeExchange",
           "SlideLineResult", "boundary_segments", "contact_search_radius", "find_contacts",
           "segment_geometry", "slide_line_apply", "slide_line_correct"]
