"""needlenav.bench.planning"""
