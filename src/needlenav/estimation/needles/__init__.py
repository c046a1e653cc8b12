"""needlenav.estimation.needles"""
