"""needlenav.estimation.needles.pbn4"""
