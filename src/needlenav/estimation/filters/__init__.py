"""needlenav.estimation.filters"""
