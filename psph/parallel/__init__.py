"""Everything that knows about ranks: the communicator, slabs, halos, migration and
load balancing. Physics (schemes, backends) never imports from here."""
